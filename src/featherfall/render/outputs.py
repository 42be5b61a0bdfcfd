"""Preview files: DIR/preview.mp4 (H.264), DIR/contact_sheet.png, DIR/trajectories.png."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

from .frames import render_frames

#: Input files looked for in the output folder, in this order, when none is given.
INPUT_NAMES = ("animation.npz", "optimized.npz", "plan.npz")
#: x264 constant rate factor of the previews (lower is better; 18-23 is visually good).
CRF = 20
SHEET_FRAMES = 6


class RenderError(ValueError):
    """A preview that cannot be made; the message is one line naming the file or folder."""


# -- video ----------------------------------------------------------------------------------------

def _even(img: np.ndarray) -> np.ndarray:
    """Pad an odd-sized frame by repeating its last row/column (H.264 in yuv420p needs even sizes)."""
    h, w = img.shape[:2]
    if h % 2 or w % 2:
        img = np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return img


def write_video(path, frames_iter, fps: float, *, crf: int = CRF) -> Path:
    """Write (H, W, 3) uint8 RGB frames as an H.264 MP4 (yuv420p, even dimensions, CRF ``crf``,
    faststart) via imageio-ffmpeg's bundled ffmpeg; written under a temporary name and renamed.
    Returns the path.  Raises RenderError for no frames or frames of changing size."""
    import imageio_ffmpeg

    path = Path(path)
    tmp = path.with_name("." + path.stem + ".tmp" + path.suffix)
    it = iter(frames_iter)
    try:
        first = next(it)
    except StopIteration:
        raise RenderError(f"{path}: no frames to write") from None
    first = _even(np.asarray(first, np.uint8))
    h, w = first.shape[:2]
    writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), pix_fmt_in="rgb24", pix_fmt_out="yuv420p", fps=float(fps),
                                         codec="libx264", quality=None, macro_block_size=1, ffmpeg_log_level="error",
                                         output_params=["-crf", str(int(crf)), "-preset", "veryfast",
                                                        "-movflags", "+faststart"])
    try:
        writer.send(None)
        writer.send(np.ascontiguousarray(first))
        for k, img in enumerate(it, start=1):
            img = _even(np.asarray(img, np.uint8))
            if img.shape[:2] != (h, w):
                raise RenderError(f"{path}: frame {k} is {img.shape[1]}x{img.shape[0]}, the first was {w}x{h}")
            writer.send(np.ascontiguousarray(img))
        writer.close()
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


def video_info(path) -> dict:
    """Decode a video with imageio-ffmpeg (independent of the writer): {frames, width, height,
    codec, fps, pix_fmt}.  ``frames`` counts decoded frames."""
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    count = sum(1 for _ in gen)
    w, h = meta["size"]
    codec = str(meta.get("codec", "")).split()[0] if meta.get("codec") else ""
    return {"frames": count, "width": int(w), "height": int(h), "codec": codec, "fps": float(meta.get("fps", 0)),
            "pix_fmt": str(meta.get("pix_fmt", "")).split("(")[0]}


# -- pictures -------------------------------------------------------------------------------------

def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):
        return ImageFont.load_default()


def write_contact_sheet(path, frames: list, labels, *, columns: int | None = None, thumb_width: int = 320) -> Path:
    """A grid PNG of ``frames`` ((H, W, 3) uint8 each), each with its label (e.g. a frame
    number) in a strip below it; thumbnails ``thumb_width`` px wide (never enlarged)."""
    from PIL import Image, ImageDraw

    frames = [np.asarray(f, np.uint8) for f in frames]
    labels = [str(x) for x in labels]
    if not frames:
        raise RenderError(f"{path}: no frames for a contact sheet")
    if len(labels) != len(frames):
        raise ValueError(f"{len(labels)} labels for {len(frames)} frames")
    cols = columns or min(3, len(frames))
    rows = math.ceil(len(frames) / cols)
    h0, w0 = frames[0].shape[:2]
    tw = min(thumb_width, w0)
    th = max(1, round(h0 * tw / w0))
    pad, strip = 6, 20
    sheet = Image.new("RGB", (cols * (tw + pad) + pad, rows * (th + strip + pad) + pad), (250, 250, 250))
    draw = ImageDraw.Draw(sheet)
    font = _font(14)
    for k, (img, label) in enumerate(zip(frames, labels)):
        r, c = divmod(k, cols)
        x, y = pad + c * (tw + pad), pad + r * (th + strip + pad)
        sheet.paste(Image.fromarray(img).resize((tw, th), Image.Resampling.LANCZOS), (x, y))
        draw.text((x + 2, y + th + 2), label, fill=(20, 20, 20), font=font)
    path = Path(path)
    sheet.save(path)
    return path


def write_trajectories_png(path, scene, names, positions, annotations=None, title: str | None = None) -> Path:
    """Trajectories picture (3-D view and top view; constraints marked, obstacles drawn):
    :func:`featherfall.planning.plot.plot_plan`, with the paths coloured by ``annotations``
    ((F, n) 0/1; all laminar when None)."""
    from ..planning.plot import plot_plan

    positions = np.asarray(positions, float)
    ann = np.zeros(positions.shape[:2], np.int8) if annotations is None else np.asarray(annotations)
    return plot_plan(scene, positions, ann, [str(n) for n in names], Path(path),
                     title=title or f"{scene.name}: trajectories (red: vortex, blue: laminar)")


# -- everything -----------------------------------------------------------------------------------

def _writable_folder(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise RenderError(f"{out}: the output folder is a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".render-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise RenderError(f"{out}: cannot write the output folder ({exc.strerror or exc})") from None


def _input_file(out: Path, animation_path) -> Path:
    if animation_path is not None:
        p = Path(animation_path)
        if not p.is_file():
            raise RenderError(f"{p}: no such file")
        return p
    for name in INPUT_NAMES:
        if (out / name).is_file():
            return out / name
    raise RenderError(f"{out}: no input file (looked for {', '.join(INPUT_NAMES)})")


def sheet_indices(frames: int, count: int = SHEET_FRAMES) -> list[int]:
    """``count`` evenly spaced frame indices from first to last (fewer for short clips)."""
    return sorted({int(round(x)) for x in np.linspace(0, frames - 1, min(count, frames))})


def render_outputs(out_dir, scene, animation_path=None, width: int = 640, height: int = 360, *,
                   backend: str = "auto", msaa: int | None = None) -> dict:
    """Render the previews of ``scene`` from a plan-layout file into ``out_dir``.

    The input is ``animation_path`` or the first of DIR/animation.npz, DIR/optimized.npz,
    DIR/plan.npz (checked against the scene with ``read_plan``); meshes are
    ``model_mesh(obj.model, obj.size, seed=scene.seed)``, built once per (model, size).
    Writes DIR/preview.mp4, DIR/contact_sheet.png and DIR/trajectories.png and returns
    {paths, input, backend, renderer, fallback_reason, msaa, frames, width, height, seconds,
    render_seconds, fps_rendered}: ``seconds`` is the wall time of the whole call,
    ``fps_rendered`` frames per second of rendering alone (encoding excluded).
    Raises RenderError (a ValueError, one line naming the file or folder) for a missing or bad
    input or an output folder that cannot be written.
    """
    from ..models import model_mesh
    from ..planning.plan import PlanFileError, read_plan

    t0 = time.perf_counter()
    out = Path(out_dir)
    _writable_folder(out)
    src = _input_file(out, animation_path)
    try:
        plan = read_plan(src, scene)
    except PlanFileError as exc:
        raise RenderError(str(exc)) from None
    names = [str(x) for x in plan["names"]]
    positions, orientations = plan["positions"], plan["orientations"]
    fps = float(plan["fps"])
    cache: dict = {}
    meshes = []
    for nm in names:
        obj = scene.object(nm)
        key = (obj.model, float(obj.size))
        if key not in cache:
            cache[key] = model_mesh(obj.model, obj.size, seed=scene.seed)
        meshes.append(cache[key])
    frames = render_frames(scene, names, positions, orientations, meshes, width, height, backend=backend, msaa=msaa)
    F = len(positions)
    wanted = sheet_indices(F)
    kept: dict[int, np.ndarray] = {}

    def stream():
        for k, img in enumerate(frames):
            if k in wanted:
                kept[k] = img
            yield img

    paths = {"video": out / "preview.mp4", "contact_sheet": out / "contact_sheet.png",
             "trajectories": out / "trajectories.png"}
    try:
        write_video(paths["video"], stream(), fps)
    finally:
        frames.close()
    write_contact_sheet(paths["contact_sheet"], [kept[k] for k in wanted], [f"frame {k}" for k in wanted])
    write_trajectories_png(paths["trajectories"], scene, names, positions, plan["annotations"])
    seconds = time.perf_counter() - t0
    return {"paths": {k: str(v) for k, v in paths.items()}, "input": str(src), "backend": frames.backend,
            "renderer": frames.renderer, "fallback_reason": frames.fallback_reason, "msaa": frames.msaa,
            "frames": frames.count, "width": int(width), "height": int(height), "seconds": seconds,
            "render_seconds": frames.render_seconds,
            "fps_rendered": frames.count / frames.render_seconds if frames.render_seconds > 0 else float("inf")}
