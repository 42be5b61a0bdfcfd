"""``render_frames``: pick a backend (OpenGL on EGL, else the NumPy rasteriser) and render."""

from __future__ import annotations

import time

import numpy as np

from . import shapes
from .camera import Camera, preview_camera

BACKENDS = ("auto", "gl", "cpu")
#: 4x MSAA on by default only where the GL renderer is a real GPU; llvmpipe renders without it
#: to keep >= 20 frames/s at 640 × 360 (see docs/design.md, Previews).
DEFAULT_MSAA_GPU = 4


def _mesh_list(names, meshes) -> list:
    if isinstance(meshes, dict):
        missing = [n for n in names if n not in meshes]
        if missing:
            raise ValueError(f"no mesh for objects {missing}")
        return [meshes[n] for n in names]
    if hasattr(meshes, "vertices"):
        return [meshes] * len(names)
    meshes = list(meshes)
    if len(meshes) != len(names):
        raise ValueError(f"{len(meshes)} meshes for {len(names)} objects")
    return meshes


def _colour_of(scene, name, mesh):
    model = getattr(mesh, "name", "")
    try:
        model = scene.object(name).model
    except (KeyError, AttributeError):
        pass
    return shapes.MODEL_COLOURS.get(model, shapes.DEFAULT_MODEL_COLOUR)


class Frames:
    """An iterator of (H, W, 3) uint8 frames.  Attributes: ``backend`` ("gl" or "cpu"),
    ``renderer`` (a line naming the rasteriser, e.g. "llvmpipe ... / 4.5 Mesa"),
    ``fallback_reason`` (why GL was not used, or None), ``camera`` (:class:`Camera`),
    ``msaa`` (samples, 0 = none), ``render_seconds`` (time spent rendering so far)."""

    def __init__(self, renderer, positions, orientations, frames, fallback_reason=None):
        self._r = renderer
        self.backend = renderer.backend
        self.renderer = renderer.info
        self.camera: Camera = renderer.camera
        self.msaa = getattr(renderer, "samples", 0)
        self.fallback_reason = fallback_reason
        self._pos, self._ori = positions, orientations
        self._frames = iter(frames)
        self.render_seconds = 0.0
        self.count = 0

    def __iter__(self):
        return self

    def __next__(self) -> np.ndarray:
        try:
            f = next(self._frames)
        except StopIteration:
            self.close()
            raise
        t0 = time.perf_counter()
        img = self._r.render(self._pos[f], self._ori[f])
        self.render_seconds += time.perf_counter() - t0
        self.count += 1
        return img

    def render(self, positions, orientations) -> np.ndarray:
        """One frame of explicit object states ((n, 3), (n, 4))."""
        return self._r.render(np.asarray(positions, float), np.asarray(orientations, float))

    def close(self) -> None:
        """Release the GL context (also done when the frames run out); idempotent."""
        self._r.release()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def render_frames(scene, names, positions, orientations, meshes, width: int = 640, height: int = 360,
                  frames=None, *, backend: str = "auto", msaa: int | None = None, camera: Camera | None = None
                  ) -> Frames:
    """Render the objects ``names`` (n) of ``scene`` at ``positions`` (F, n, 3) m and
    ``orientations`` (F, n, 4) w-first quaternions, for the frame indices ``frames`` (default
    all), as (height, width, 3) uint8 RGB images.

    ``meshes``: one :class:`~featherfall.models.Mesh` per name (a list, or a dict by name, or
    one mesh for all); the same Mesh object given twice is uploaded once.  ``backend``: "gl"
    (moderngl on EGL; raises if no context can be made), "cpu" (NumPy rasteriser) or "auto"
    (GL when a context can be created, else CPU).  ``msaa``: samples for GL (default 4 on a GPU,
    0 on llvmpipe).  ``camera``: default :func:`preview_camera`, framing where the objects go, seen past the obstacles.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    width, height = int(width), int(height)
    if width < 2 or height < 2:
        raise ValueError(f"image size {width}x{height} is too small")
    names = [str(n) for n in names]
    positions = np.asarray(positions, dtype=np.float64)
    orientations = np.asarray(orientations, dtype=np.float64)
    n = len(names)
    if positions.ndim != 3 or positions.shape[1:] != (n, 3):
        raise ValueError(f"positions must be (frames, {n}, 3), got {positions.shape}")
    if orientations.shape != positions.shape[:2] + (4,):
        raise ValueError(f"orientations must be {positions.shape[:2] + (4,)}, got {orientations.shape}")
    mesh_list = _mesh_list(names, meshes)
    colours = [_colour_of(scene, nm, m) for nm, m in zip(names, mesh_list)]
    cam = camera or preview_camera(scene, positions, width, height)
    idx = range(len(positions)) if frames is None else [int(f) for f in frames]
    reason = None
    if backend in ("auto", "gl"):
        try:
            from .gl import GLRenderer, create_context

            ctx = create_context()
        except Exception as exc:  # noqa: BLE001 - moderngl / EGL / driver missing: any failure
            if backend == "gl":
                raise RuntimeError(f"no OpenGL (EGL) context: {type(exc).__name__}: {exc}".splitlines()[0]) from exc
            reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        else:
            if msaa is None:
                soft = any(s in ctx.info.get("GL_RENDERER", "").lower() for s in ("llvmpipe", "softpipe", "swrast"))
                msaa = 0 if soft else DEFAULT_MSAA_GPU
            try:
                r = GLRenderer(scene, mesh_list, colours, cam, msaa=msaa, ctx=ctx)
            except Exception as exc:  # noqa: BLE001 - a driver that cannot run the shaders
                ctx.release()
                if backend == "gl":
                    raise
                reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
            else:
                return Frames(r, positions, orientations, idx)
    from .cpu import CPURenderer

    return Frames(CPURenderer(scene, mesh_list, colours, cam), positions, orientations, idx, fallback_reason=reason)
