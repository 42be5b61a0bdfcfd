"""Generators that turn a few numbers into many targets or starts.

* :func:`helix_points` — the points of a helical partial trajectory (§2, Fig. 4).
* :func:`place_starts` — non-overlapping start positions for a ``[[group]]``.
* :func:`text_contours`, :func:`text_candidates`, :func:`image_candidates` —
  a text or a black-and-white image as a filled 2-D region, sampled densely.
* :func:`spread_points` — ``n`` well-spread targets inside such a region.
* :func:`pattern_frame`, :func:`place_on_plane` — the region laid on the
  ground or on a plane in the air.
* :func:`assign_targets` — each object to one target, least total distance.

2-D pattern coordinates ("pattern units") have x to the right and y up; a
text is measured in font units of size 1, an image in pixels.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

# Streams of the scene seed (``default_rng([seed, stream, index])``).
GROUP_STREAM = 1
PATTERN_STREAM = 2
RELEASE_STREAM = 3  # a group's release frames drawn in its start_frame range

MAX_IMAGE_PIXELS = 4096 * 4096
MAX_PATTERN_OBJECTS = 2000  # optimal assignment costs O(n^3): ~5 s at this size
_MAX_CANDIDATES = 200_000


def seeded_rng(seed: int, stream: int, index: int) -> np.random.Generator:
    """The generator for item ``index`` of a kind of random draw (groups or patterns)."""
    return np.random.default_rng([seed, stream, index])


# --------------------------------------------------------------------------- helix

def perpendicular(axis: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to ``axis`` (3,): world +X projected onto the
    plane normal to the axis, or world +Z when the axis is within ~25 degrees of X."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(a[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    e = ref - (ref @ a) * a
    return e / np.linalg.norm(e)


def helix_points(center, axis, radius: float, turns: float, n: int, *, pitch: float | None = None,
                 length: float | None = None, phase: float = 0.0) -> np.ndarray:
    """Points of a helix, one per frame (§2 partial trajectory).

    The helix winds around the line through ``center`` with direction ``axis``
    (normalised here), right-handed about the axis, starting level with
    ``center`` and advancing along ``axis`` by ``length`` metres in total
    (default ``pitch * turns``, and ``pitch`` defaults to ``2 * radius``: one
    diameter per turn).  Point ``i`` of ``n`` (``t = i / (n - 1)``) is::

        center + length * t * a + radius * (cos th * e1 + sin th * e2),
        th = 2 pi turns t + phase (degrees -> radians)

    with ``a`` the unit axis, ``e1 = perpendicular(a)``, ``e2 = a x e1``.
    Returns (n, 3) metres.
    """
    a = np.asarray(axis, float)
    norm = np.linalg.norm(a)
    if not norm > 1e-12:
        raise ValueError("axis must be a non-zero vector")
    a = a / norm
    if length is None:
        length = (2.0 * radius if pitch is None else pitch) * turns
    e1 = perpendicular(a)
    e2 = np.cross(a, e1)
    t = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    th = 2.0 * math.pi * turns * t + math.radians(phase)
    return (np.asarray(center, float) + (length * t)[:, None] * a
            + radius * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2))


# --------------------------------------------------------------------------- groups

def place_starts(rng: np.random.Generator, lower, upper, count: int, spacing: float, is_free,
                 avoid: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Draw ``count`` start positions in the box ``[lower, upper]`` (a flat or
    degenerate box is allowed).

    Random candidates are accepted in draw order when at least ``spacing``
    (metres) from every accepted point and every point of ``avoid`` (m, 3);
    if too few fit, the spacing is halved and the remaining candidates are
    tried again, so the result is as far apart as the region allows.
    ``is_free(points (m, 3)) -> (m,) bool`` rejects candidates (obstacles).
    Returns ((count, 3) positions, the spacing that was finally used).
    Raises ValueError when no candidate is free.
    """
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    m = int(min(max(32 * count, 1024), _MAX_CANDIDATES))
    cand = rng.uniform(lo, hi, size=(m, 3))
    cand = cand[is_free(cand)]
    if len(cand) == 0:
        raise ValueError("no point of the region is clear of obstacles")
    avoid = np.zeros((0, 3)) if avoid is None else np.asarray(avoid, float).reshape(-1, 3)
    chosen: list[np.ndarray] = []
    used = np.zeros(len(cand), bool)
    d = float(spacing)
    while True:
        grid: dict[tuple, list[np.ndarray]] = {}

        def key(p):
            return tuple(np.floor(p / d).astype(np.int64)) if d > 0 else (0, 0, 0)

        def add(p):
            grid.setdefault(key(p), []).append(p)

        def clear(p) -> bool:
            if d <= 0:
                return True
            k = key(p)
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for dz in (-1, 0, 1):
                        for q in grid.get((k[0] + dx, k[1] + dy, k[2] + dz), ()):
                            if np.sum((p - q) ** 2) < d * d:
                                return False
            return True

        for p in (*avoid, *chosen):
            add(p)
        for i in np.flatnonzero(~used):
            p = cand[i]
            if clear(p):
                chosen.append(p)
                used[i] = True
                add(p)
                if len(chosen) == count:
                    return np.array(chosen), d
        if d <= 1e-9 * max(1.0, float(np.max(hi - lo))):
            # a single free point: reuse candidates (only when the region is one point)
            while len(chosen) < count:
                chosen.append(cand[len(chosen) % len(cand)])
            return np.array(chosen), 0.0
        d = d / 2.0 if d > 1e-6 else 0.0


def min_spacing(points: np.ndarray) -> float:
    """Smallest distance between two of ``points`` (n, d); inf for n < 2."""
    from scipy.spatial import cKDTree  # imported here: a fifth of a second, and most commands need none

    p = np.asarray(points, float)
    if len(p) < 2:
        return math.inf
    dist, _ = cKDTree(p).query(p, k=2)
    return float(dist[:, 1].min())


# --------------------------------------------------------------------------- text and images

def text_contours(text: str, font: str = "DejaVu Sans", weight: str = "bold") -> list[np.ndarray]:
    """Closed outlines of ``text`` set in ``font`` at size 1, curves flattened
    to polylines: a list of (m, 2) arrays in pattern units.  Inside is decided
    by the even-odd rule over all outlines (holes of 'O', 'A' ...).
    Raises ValueError for an unknown font or a text without glyph outlines.
    """
    from matplotlib.font_manager import FontProperties, findfont
    from matplotlib.path import Path as MplPath
    from matplotlib.textpath import TextPath

    prop = FontProperties(family=font, weight=weight)
    try:
        findfont(prop, fallback_to_default=False)
    except ValueError:
        raise ValueError(f"font {font!r} is not installed (the default 'DejaVu Sans' ships with matplotlib)") from None
    if not text.strip():
        raise ValueError(f"text {text!r} has no visible glyphs")
    try:
        path = TextPath((0.0, 0.0), text, size=1.0, prop=prop)
    except Exception as e:  # the font machinery's own errors, whatever their type
        raise ValueError(f"cannot set text {text!r} in font {font!r}: {e}") from None
    contours: list[np.ndarray] = []
    current: list[np.ndarray] = []
    last = None
    ts = np.linspace(0.0, 1.0, 9)[1:, None]
    for verts, code in path.iter_segments(curves=True, simplify=False):
        v = np.asarray(verts, float).reshape(-1, 2)
        if code == MplPath.MOVETO:
            if len(current) > 2:
                contours.append(np.array(current))
            current, last = [v[0]], v[0]
        elif code == MplPath.LINETO:
            current.append(v[0])
            last = v[0]
        elif code == MplPath.CURVE3:
            c, e = v[0], v[1]
            pts = (1 - ts) ** 2 * last + 2 * (1 - ts) * ts * c + ts ** 2 * e
            current.extend(pts)
            last = e
        elif code == MplPath.CURVE4:
            c1, c2, e = v[0], v[1], v[2]
            pts = ((1 - ts) ** 3 * last + 3 * (1 - ts) ** 2 * ts * c1 + 3 * (1 - ts) * ts ** 2 * c2
                   + ts ** 3 * e)
            current.extend(pts)
            last = e
        elif code == MplPath.CLOSEPOLY:
            if len(current) > 2:
                contours.append(np.array(current))
            current = []
    if len(current) > 2:
        contours.append(np.array(current))
    if not contours:
        raise ValueError(f"text {text!r} has no visible glyphs")
    return contours


def inside_contours(contours: list[np.ndarray], points: np.ndarray) -> np.ndarray:
    """Even-odd point-in-region test: (n, 2) -> (n,) bool."""
    from matplotlib.path import Path as MplPath

    p = np.asarray(points, float).reshape(-1, 2)
    inside = np.zeros(len(p), bool)
    for c in contours:
        inside ^= MplPath(c, closed=False).contains_points(p)
    return inside


def _grid(lower, upper, step) -> np.ndarray:
    xs = np.arange(lower[0] + step / 2, upper[0], step)
    ys = np.arange(lower[1] + step / 2, upper[1], step)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    return np.column_stack([gx.ravel(), gy.ravel()])


def text_candidates(contours: list[np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense grid samples inside the text region, at least ~20 per wanted target.

    Returns (candidates (m, 2), bbox lower (2,), bbox upper (2,)) in pattern units.
    """
    allv = np.concatenate(contours)
    lo, hi = allv.min(0), allv.max(0)
    ext = hi - lo
    want = max(20 * n, 2000)
    step = math.sqrt(ext[0] * ext[1] / (2.0 * want))
    for _ in range(8):
        g = _grid(lo, hi, step)
        c = g[inside_contours(contours, g)]
        if len(c) >= want or len(g) > _MAX_CANDIDATES:
            break
        step /= 2.0
    if len(c) < n:
        raise ValueError(f"the text's glyphs are too thin to hold {n} targets")
    return c, lo, hi


def image_dark_mask(path: Path, threshold: float = 0.5) -> np.ndarray:
    """(rows, cols) bool of dark pixels (grey value below ``threshold``, 0..1);
    row 0 is the top of the image.  Raises ValueError on an unreadable image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            if im.width * im.height > MAX_IMAGE_PIXELS:
                raise ValueError(f"image is {im.width}x{im.height} pixels; at most {MAX_IMAGE_PIXELS} are read")
            if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
                # transparent pixels count as white paper
                rgba = im.convert("RGBA")
                bg = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                grey = np.asarray(Image.alpha_composite(bg, rgba).convert("L"), float) / 255.0
            else:
                grey = np.asarray(im.convert("L"), float) / 255.0
    except (OSError, UnidentifiedImageError) as e:
        raise ValueError(f"cannot read image {str(path)!r}: {e}") from None
    return grey < threshold


def image_candidates(dark: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples inside the dark pixels: pixel centres, subdivided into s x s
    sub-pixel centres when there are fewer than ~20 per wanted target.

    Pattern units: one pixel = 1, x to the right, y up; pixel (row r, col c)
    covers ``[c, c + 1] x [rows - 1 - r, rows - r]``.
    Returns (candidates (m, 2), (0, 0), (cols, rows)).
    """
    rows, cols = dark.shape
    r, c = np.nonzero(dark)
    if len(r) == 0:
        raise ValueError("the image has no dark pixels")
    s = max(1, math.ceil(math.sqrt(20.0 * n / len(r))))
    s = max(1, min(s, int(math.sqrt(_MAX_CANDIDATES / len(r)))))
    sub = (np.arange(s) + 0.5) / s
    ox, oy = np.meshgrid(sub, sub, indexing="xy")
    x = (c[:, None] + ox.ravel()[None, :]).ravel()
    y = ((rows - 1 - r)[:, None] + oy.ravel()[None, :]).ravel()
    cand = np.column_stack([x, y]).astype(float)
    if len(cand) < n:
        raise ValueError(f"the image's dark area is too small to hold {n} distinct targets")
    return cand, np.zeros(2), np.array([cols, rows], float)


def spread_points(candidates: np.ndarray, n: int, rng: np.random.Generator, iterations: int = 25) -> np.ndarray:
    """``n`` distinct candidates spread evenly over the region they sample.

    Lloyd's k-means (k = n) over the candidates, started from ``n`` distinct
    random candidates; then each cluster centre snaps to the nearest unused
    candidate, so every result is a candidate (inside the region) even where
    the region is not convex.  Returns (n, d).

    Written here rather than calling ``scipy.cluster.vq.kmeans2`` because that
    compares every candidate with every centre (O(m k) per iteration), which
    is minutes for thousands of targets; a KD-tree makes the assignment step
    O(m log k).
    """
    from scipy.spatial import cKDTree  # imported here: a fifth of a second, and most commands need none

    c = np.asarray(candidates, float)
    m = len(c)
    if n >= m:
        return c[:n].copy()
    centres = c[rng.choice(m, size=n, replace=False)]
    for _ in range(iterations):
        _, label = cKDTree(centres).query(c)
        counts = np.bincount(label, minlength=n)
        sums = np.stack([np.bincount(label, weights=c[:, j], minlength=n) for j in range(c.shape[1])], axis=1)
        empty = counts == 0
        new = np.where(empty[:, None], centres, sums / np.maximum(counts, 1)[:, None])
        if np.allclose(new, centres, rtol=0, atol=1e-12):
            break
        centres = new
    tree = cKDTree(c)
    used = np.zeros(m, bool)
    out = np.empty((n, c.shape[1]))
    for i, centre in enumerate(centres):
        k = 8
        while True:
            _, idx = tree.query(centre, k=min(k, m))
            idx = np.atleast_1d(idx)
            free = idx[~used[idx]]
            if len(free) or k >= m:
                break
            k *= 4
        j = free[0] if len(free) else np.flatnonzero(~used)[0]
        used[j] = True
        out[i] = c[j]
    return out


# --------------------------------------------------------------------------- placement

def pattern_frame(pattern_lower, pattern_upper, *, width: float | None, height: float | None,
                  origin, u, v) -> dict:
    """How pattern units map to the scene: the pattern's bounding box is
    scaled uniformly to ``width`` (along u) or ``height`` (along v) metres —
    to fit inside both, centred, when both are given — with its lower-left
    corner at ``origin``.  u, v are normalised here.

    Returns a JSON-safe dict: origin, u, v (unit), scale (m per pattern unit),
    shift (2,) metres inside the rectangle, extent (2,) metres of the
    rectangle, pattern_lower (2,) pattern units.
    """
    lo, hi = np.asarray(pattern_lower, float), np.asarray(pattern_upper, float)
    ext = hi - lo
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    if width is not None and height is not None:
        scale = min(width / ext[0], height / ext[1])
        rect = np.array([width, height])
    elif width is not None:
        scale = width / ext[0]
        rect = np.array([width, ext[1] * scale])
    else:
        scale = height / ext[1]
        rect = np.array([ext[0] * scale, height])
    shift = (rect - ext * scale) / 2.0
    return {"origin": np.asarray(origin, float).tolist(), "u": u.tolist(), "v": v.tolist(), "scale": float(scale),
            "shift": shift.tolist(), "extent": rect.tolist(), "pattern_lower": lo.tolist()}


def ground_frame(pattern_lower, pattern_upper, *, width, height, center_xz, ground_y: float) -> dict:
    """:func:`pattern_frame` for a pattern lying on the plane ``y = ground_y``,
    readable from above: pattern x along world +X, pattern y along world -Z,
    the rectangle centred at ``center_xz``."""
    probe = pattern_frame(pattern_lower, pattern_upper, width=width, height=height,
                          origin=np.zeros(3), u=[1, 0, 0], v=[0, 0, -1])
    w, h = probe["extent"]
    origin = [center_xz[0] - w / 2.0, ground_y, center_xz[1] + h / 2.0]
    return pattern_frame(pattern_lower, pattern_upper, width=width, height=height,
                         origin=origin, u=[1, 0, 0], v=[0, 0, -1])


def place_on_plane(points_2d: np.ndarray, frame: dict) -> np.ndarray:
    """Pattern units (n, 2) -> scene positions (n, 3) metres, per ``frame``."""
    q = ((np.asarray(points_2d, float) - frame["pattern_lower"]) * frame["scale"] + frame["shift"])
    return (np.asarray(frame["origin"]) + q[:, :1] * np.asarray(frame["u"])
            + q[:, 1:2] * np.asarray(frame["v"]))


def plane_to_pattern(points: np.ndarray, frame: dict) -> np.ndarray:
    """Inverse of :func:`place_on_plane` (least squares off the plane): (n, 3) -> (n, 2)."""
    basis = np.column_stack([frame["u"], frame["v"]])  # (3, 2)
    rel = np.asarray(points, float) - np.asarray(frame["origin"])
    q, *_ = np.linalg.lstsq(basis, rel.T, rcond=None)
    return (q.T - frame["shift"]) / frame["scale"] + frame["pattern_lower"]


# --------------------------------------------------------------------------- assignment

def assign_targets(starts: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Optimal assignment of n objects to n targets: the permutation ``perm``
    minimising ``sum_i |starts[i] - targets[perm[i]]|`` (Euclidean, metres).
    starts, targets: (n, 3).  Returns (n,) int."""
    from scipy.optimize import linear_sum_assignment  # a third of a second of import: only here
    from scipy.spatial.distance import cdist

    cost = cdist(np.asarray(starts, float), np.asarray(targets, float))
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(len(rows), int)
    perm[rows] = cols
    return perm
