"""Procedural RGBA textures of the built-in models (§7): leaves with veins, feathers with barbs.

Every texture is a square (res, res, 4) uint8 RGBA image drawn in UV space: texel column
``u · res``, row ``(1 − v) · res`` (row 0 is the top of the image, v = 0 its bottom: the OBJ /
OpenGL convention).  Alpha is a cut-out: 255 inside the model's outline (grown by one texel so
that vertices on the outline sample opaque texels), 0 outside.  Colours vary by seeded value
noise, so a texture is deterministic for its ``numpy.random.Generator``.

Geometry (outline, veins, rachis, barb directions) comes from :mod:`.procedural`, already in
UV coordinates; nothing here knows metres.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFilter

# name -> two colours (RGB) blended by large-scale noise, then a third for blotches
MAPLE_PALETTES = (
    ((176, 30, 22), (222, 96, 30), (250, 190, 60)),     # red to orange
    ((232, 150, 28), (248, 206, 62), (190, 70, 24)),    # orange to yellow
    ((96, 140, 40), (204, 190, 52), (200, 90, 30)),     # green turning yellow
    ((140, 18, 24), (196, 40, 30), (236, 120, 40)),     # deep red
)
LEAF_GREENS = ((54, 104, 30), (104, 150, 44), (140, 170, 60))
FEATHER_PALETTES = (
    ((236, 234, 228), (250, 250, 246), (200, 198, 192)),    # white
    ((128, 128, 132), (170, 170, 172), (86, 86, 92)),       # grey
    ((112, 78, 48), (160, 118, 74), (62, 42, 28)),          # brown (barred)
)


def value_noise(rng: np.random.Generator, res: int, cells: int) -> np.ndarray:
    """(res, res) float32 smooth noise in [0, 1]: a (cells+1)² random lattice, bicubic-upsampled."""
    lattice = rng.random((cells + 1, cells + 1)).astype(np.float32)
    img = Image.fromarray(lattice, mode="F").resize((res, res), Image.BICUBIC)
    return np.clip(np.asarray(img, dtype=np.float32), 0.0, 1.0)


def fractal_noise(rng: np.random.Generator, res: int, cells=(4, 12, 40), weights=(0.55, 0.3, 0.15)) -> np.ndarray:
    """(res, res) float32 in [0, 1]: weighted octaves of :func:`value_noise`, renormalised."""
    n = sum(w * value_noise(rng, res, c) for c, w in zip(cells, weights))
    lo, hi = float(n.min()), float(n.max())
    return (n - lo) / max(hi - lo, 1e-6)


def _px(uv: np.ndarray, res: int) -> list[tuple[float, float]]:
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return [(float(u * res), float((1.0 - v) * res)) for u, v in uv]


def _lerp(c0, c1, t: np.ndarray) -> np.ndarray:
    c0 = np.asarray(c0, np.float32)
    c1 = np.asarray(c1, np.float32)
    return c0 + (c1 - c0) * t[..., None]


def cutout_alpha(outline_uv: np.ndarray, res: int, extra_uv=()) -> np.ndarray:
    """(res, res) uint8: 255 inside the polygon ``outline_uv`` (and any ``extra_uv`` polygons),
    grown by one texel; 0 elsewhere."""
    mask = Image.new("L", (res, res), 0)
    draw = ImageDraw.Draw(mask)
    for poly in (outline_uv, *extra_uv):
        draw.polygon(_px(poly, res), fill=255, outline=255)
    return np.asarray(mask.filter(ImageFilter.MaxFilter(3)), dtype=np.uint8)


def _draw_lines(rgb: np.ndarray, lines, res: int) -> np.ndarray:
    """Draw ``lines`` = [(polyline_uv, width_px, (r, g, b))] onto a copy of ``rgb``."""
    img = Image.fromarray(rgb, mode="RGB")
    draw = ImageDraw.Draw(img)
    for poly, width, colour in lines:
        pts = _px(poly, res)
        if len(pts) >= 2:
            draw.line(pts, fill=tuple(int(c) for c in colour), width=max(1, int(round(width))), joint="curve")
    return np.asarray(img, dtype=np.uint8)


def _rgba(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    out = np.empty(rgb.shape[:2] + (4,), dtype=np.uint8)
    out[..., :3] = rgb
    out[..., 3] = alpha
    return out


def leaf_texture(outline_uv: np.ndarray, veins: list[tuple[np.ndarray, float]], rng: np.random.Generator,
                 palette: str = "green", res: int = 512) -> np.ndarray:
    """(res, res, 4) uint8 RGBA of a leaf.

    outline_uv: (k, 2) polygon in UV; veins: [(polyline_uv (j, 2), width in texels)], the
    midrib first; palette ``"green"`` (elliptic leaf) or ``"maple"`` (a seeded autumn palette
    of greens, yellows, oranges and reds).  Veins are drawn lighter than the blade.
    """
    if palette == "maple":
        c0, c1, c2 = MAPLE_PALETTES[int(rng.integers(len(MAPLE_PALETTES)))]
    elif palette == "green":
        c0, c1, c2 = LEAF_GREENS
    else:
        raise ValueError(f"unknown leaf palette {palette!r}")
    base = fractal_noise(rng, res)
    blotch = np.clip((value_noise(rng, res, 6) - 0.62) / 0.25, 0.0, 1.0) * (0.8 if palette == "maple" else 0.35)
    fine = value_noise(rng, res, 96) - 0.5
    rgb = _lerp(c0, c1, base)
    rgb = rgb + (np.asarray(c2, np.float32) - rgb) * blotch[..., None]
    rgb = rgb * (1.0 + 0.12 * fine[..., None])
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    vein_colour = np.clip(0.55 * np.asarray(c1, float) + 0.45 * np.array([236.0, 226.0, 150.0]), 0, 255)
    rgb = _draw_lines(rgb, [(p, w, vein_colour) for p, w in veins], res)
    return _rgba(rgb, cutout_alpha(outline_uv, res))


def feather_texture(outline_uv: np.ndarray, rachis_uv: np.ndarray, barbs: list[tuple[np.ndarray, int]],
                    rng: np.random.Generator, res: int = 512) -> np.ndarray:
    """(res, res, 4) uint8 RGBA of a feather.

    outline_uv: (k, 2) ragged outline of vanes and rachis together; rachis_uv: (j, 2) polygon of
    the rachis strip, drawn ivory; barbs: [(segment_uv (2, 2), side ±1)], fine oblique lines from
    the rachis to beyond the vane edge (the alpha cut-out trims them).  A seeded palette gives a
    white, grey or brown (barred) feather with noise variation.
    """
    k = int(rng.integers(len(FEATHER_PALETTES)))
    c0, c1, c2 = FEATHER_PALETTES[k]
    base = fractal_noise(rng, res, cells=(3, 10), weights=(0.7, 0.3))
    rgb = _lerp(c0, c1, base)
    if k == 2:      # bars across the vanes
        u = np.linspace(0.0, 1.0, res, dtype=np.float32)[None, :]
        v = np.linspace(1.0, 0.0, res, dtype=np.float32)[:, None]
        phase = float(rng.uniform(0, 2 * np.pi))
        bars = 0.5 + 0.5 * np.sin(2 * np.pi * (7.0 * u + 1.5 * np.abs(v - 0.5)) + phase)
        rgb = rgb + (np.asarray(c2, np.float32) - rgb) * (0.6 * bars ** 3)[..., None]
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    img = Image.fromarray(rgb, mode="RGB")
    draw = ImageDraw.Draw(img)
    shades = rng.uniform(0.78, 1.12, size=len(barbs))
    for (seg, _side), shade in zip(barbs, shades):
        a, b = _px(seg, res)
        colour = np.clip(np.asarray(rgb[int(np.clip(a[1], 0, res - 1)), int(np.clip(a[0], 0, res - 1))], float) * shade,
                         0, 255)
        draw.line([a, b], fill=tuple(int(c) for c in colour), width=1)
    draw.polygon(_px(rachis_uv, res), fill=(236, 226, 200), outline=(214, 204, 178))
    rgb = np.asarray(img, dtype=np.uint8)
    return _rgba(rgb, cutout_alpha(outline_uv, res, extra_uv=(rachis_uv,)))
