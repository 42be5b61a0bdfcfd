"""Procedural built-in models (§7): an elliptic leaf, a maple leaf and a feather.

Each model is drawn as a flat outline in the x–z plane (tip along +X, unit length), triangulated
with SciPy's Delaunay (:func:`triangulate`: the outline plus a hexagonal grid of interior points,
so the surface can bend, with encroached outline segments split so that they are mesh edges, and
only the triangles inside the outline kept; SciPy rather than Shewchuk's Triangle for its
licence), then curved by moving vertices in Y only (a leaf: cupped across its width and arched
along its length; a feather: the rachis arched along its length and the vanes drooping).  Faces are oriented so that their
right-hand normals face +Y (upper side); vertex normals are area-weighted face normals; UVs are
the planar projection of the flat outline onto [0, 1]² (u along x, v along z; see
:mod:`.textures` for the texel convention); the texture is an alpha cut-out of the outline.
Finally every model is recentred at its centre of mass (thin shell) and scaled so that its
:attr:`~.mesh.Mesh.extent` is ``size``.

Everything random comes from ``numpy.random.default_rng([seed, <model salt>])``, so a model is
deterministic for its seed.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from . import textures
from .mesh import Mesh, vertex_normals

TEXTURE_RES = 512
_TRIANGLES = 1500           # nominal number of triangles of a model (cf. _HEX_DENSITY)
_HEX_DENSITY = 1.8          # interior triangles per nominal one (the grid spacing follows)


def _check(size: float, seed: int, curl: float) -> None:
    if not (isinstance(size, (int, float)) and math.isfinite(size) and size > 0):
        raise ValueError(f"size must be a finite number > 0 (m), got {size!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if not (isinstance(curl, (int, float)) and math.isfinite(curl)):
        raise ValueError(f"curl must be a finite number, got {curl!r}")


def _dedupe(poly: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Drop consecutive (cyclically) coincident outline points."""
    keep = np.linalg.norm(poly - np.roll(poly, 1, axis=0), axis=1) > tol
    return poly[keep]


def polygon_area(poly: np.ndarray) -> float:
    """Unsigned area of a simple polygon (k, 2) (shoelace)."""
    x, z = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(z, -1)) - np.dot(z, np.roll(x, -1))))


def _chunks(n: int, k: int, budget: int = 4_000_000):
    step = max(1, budget // max(k, 1))
    for i in range(0, n, step):
        yield slice(i, min(i + step, n))


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (n,) from each point p (n, 2) to the nearest of the segments a–b (k, 2)."""
    d = b - a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    out = np.empty(len(p))
    for sl in _chunks(len(p), len(a)):
        q = p[sl, None, :] - a[None, :, :]
        t = np.clip(np.einsum("nkj,kj->nk", q, d) / dd, 0.0, 1.0)
        r = q - t[..., None] * d[None, :, :]
        out[sl] = np.sqrt(np.einsum("nkj,nkj->nk", r, r).min(axis=1))
    return out


def inside_polygon(p, poly, tol: float = 0.0) -> np.ndarray:
    """Whether points p (n, 2) lie inside the simple polygon ``poly`` (k, 2) (even–odd rule); with
    ``tol`` > 0, points within ``tol`` of the outline count as inside too."""
    p, poly = np.atleast_2d(np.asarray(p, np.float64)), np.asarray(poly, np.float64)
    a, b = poly, np.roll(poly, -1, axis=0)
    inside = np.zeros(len(p), bool)
    for sl in _chunks(len(p), len(a)):
        x, z = p[sl, 0:1], p[sl, 1:2]
        straddle = (a[None, :, 1] > z) != (b[None, :, 1] > z)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = a[None, :, 0] + (z - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
        inside[sl] = (np.count_nonzero(straddle & (x < xc), axis=1) % 2) == 1
    if tol > 0:
        inside |= _segment_distance(p, a, b) <= tol
    return inside


def _hex_grid(lo: np.ndarray, hi: np.ndarray, h: float) -> np.ndarray:
    dz = h * math.sqrt(3) / 2
    rows = np.arange(lo[1], hi[1] + dz, dz)
    xs = np.arange(lo[0], hi[0] + h, h)
    pts = [np.stack([xs + (0.5 * h if i % 2 else 0.0), np.full(len(xs), z)], axis=1) for i, z in enumerate(rows)]
    return np.concatenate(pts)


def triangulate(outline: np.ndarray, inner: list[np.ndarray] = (), triangles: int = _TRIANGLES):
    """Triangulation of a simple polygon ``outline`` (k, 2) with interior vertices, with optional
    interior polylines ``inner`` kept as edges.  Returns (points (n, 2), triangles (m, 3)).

    SciPy's Delaunay triangulation of the outline and polylines (segments longer than 0.8 h split,
    h the spacing for about ``triangles`` equilateral triangles of the polygon's area) plus a
    hexagonal grid of spacing h inside the polygon, at least h/2 from every segment.  Segments
    whose diametral circle holds another vertex are split at their midpoint until none does
    (conforming Delaunay: every segment is then a union of Delaunay edges); triangles are kept when
    their centroid and edge midpoints lie in the polygon (within a small tolerance for the edge
    midpoints on the outline).  No randomness: the result is a function of the input."""
    outline = _dedupe(np.asarray(outline, np.float64))
    area = polygon_area(outline)
    h = math.sqrt(4 * area / (math.sqrt(3) * _HEX_DENSITY * triangles))
    scale = float(np.ptp(outline, axis=0).max())
    tol = 1e-9 * scale

    # segment vertices: the closed outline and the open polylines, long segments split
    pts, segs = [], []

    def add_chain(chain: np.ndarray, closed: bool) -> None:
        base = sum(len(q) for q in pts)
        nxt = np.roll(chain, -1, axis=0) if closed else chain[1:]
        cur = chain if closed else chain[:-1]
        out = []
        for a, b in zip(cur, nxt):
            m = max(1, math.ceil(np.linalg.norm(b - a) / (0.8 * h)))
            out.append(a + (b - a) * (np.arange(m)[:, None] / m))
        if not closed:
            out.append(chain[-1:])
        chain = np.concatenate(out)
        n = len(chain)
        idx = np.arange(base, base + n)
        segs.extend(zip(idx, np.roll(idx, -1)) if closed else zip(idx[:-1], idx[1:]))
        pts.append(chain)

    add_chain(outline, True)
    for line in inner:
        line = np.asarray(line, np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9])
        add_chain(line[keep], False)
    bpts = np.concatenate(pts)
    seg = np.asarray(segs, np.int64)

    # interior Steiner points
    grid = _hex_grid(outline.min(axis=0) + 0.25 * h, outline.max(axis=0), h)
    grid = grid[inside_polygon(grid, outline)]
    grid = grid[_segment_distance(grid, bpts[seg[:, 0]], bpts[seg[:, 1]]) >= 0.5 * h]

    # split encroached segments (Ruppert): a vertex strictly inside a segment's diametral circle
    points = np.concatenate([bpts, grid])
    for _ in range(40):
        tree = cKDTree(points)
        a, b = points[seg[:, 0]], points[seg[:, 1]]
        mid, rad = 0.5 * (a + b), 0.5 * np.linalg.norm(b - a, axis=1)
        near = tree.query_ball_point(mid, rad * (1 - 1e-9))
        bad = np.array([any(j != s0 and j != s1 for j in nb) for nb, (s0, s1) in zip(near, seg)], bool)
        bad &= rad > 1e-4 * h
        if not bad.any():
            break
        new = np.arange(len(points), len(points) + int(bad.sum()))
        points = np.concatenate([points, mid[bad]])
        split = seg[bad]
        seg = np.concatenate([seg[~bad], np.stack([split[:, 0], new], axis=1), np.stack([new, split[:, 1]], axis=1)])

    tri = Delaunay(points).simplices.astype(np.int64)
    pa, pb, pc = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    cross = (pb[:, 0] - pa[:, 0]) * (pc[:, 1] - pa[:, 1]) - (pb[:, 1] - pa[:, 1]) * (pc[:, 0] - pa[:, 0])
    keep = (np.abs(cross) > 1e-12 * scale * scale) & inside_polygon((pa + pb + pc) / 3, outline)
    for u, v in ((pa, pb), (pb, pc), (pc, pa)):
        keep[keep] &= inside_polygon(0.5 * (u[keep] + v[keep]), outline, tol)
    tri = tri[keep]
    used, tri = np.unique(tri, return_inverse=True)
    return points[used], tri.reshape(-1, 3).astype(np.int64)


class _UVMap:
    """Planar projection of the flat outline's bounding box onto [margin, 1 − margin]²."""

    def __init__(self, outline: np.ndarray, res: int = TEXTURE_RES):
        self.lo = outline.min(axis=0)
        self.span = np.maximum(outline.max(axis=0) - self.lo, 1e-12)
        self.margin = 2.0 / res

    def __call__(self, p) -> np.ndarray:
        p = np.asarray(p, np.float64)
        return self.margin + (1.0 - 2.0 * self.margin) * (p - self.lo) / self.span


def _assemble(name: str, flat: np.ndarray, tris: np.ndarray, height: np.ndarray, uvmap: _UVMap,
              texture: np.ndarray, size: float) -> Mesh:
    """Lift the flat (x, z) triangulation by ``height`` (Y), orient faces to +Y, compute normals
    and UVs, recentre at the centre of mass and scale to ``size``."""
    x, z = flat[:, 0], flat[:, 1]
    a, b, c = (flat[tris[:, k]] for k in range(3))
    # Y component of (b − a) × (c − a) for points (x, 0, z): +Y needs it positive.
    ny = (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) - (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
    faces = np.where((ny < 0)[:, None], tris[:, [0, 2, 1]], tris)
    vertices = np.stack([x, height, z], axis=1)
    mesh = Mesh(name=name, vertices=vertices, faces=faces, normals=vertex_normals(vertices, faces),
                uvs=uvmap(flat), texture=texture, double_sided=True)
    return mesh.recentred().scaled(size)


def _bezier(p0, p1, p2, n: int = 12) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * np.asarray(p0) + 2 * t * (1 - t) * np.asarray(p1) + t ** 2 * np.asarray(p2)


# ---------------------------------------------------------------------------------------------
def elliptic_leaf(size: float = 0.12, seed: int = 0, curl: float = 0.1, petiole: bool = True) -> Mesh:
    """A pointed-ellipse leaf: blade of unit length along +X (rounded base, pointed tip, width
    0.34–0.46 of the length, slightly asymmetric), an optional short petiole stub at −X, a
    midrib and 6–8 secondary veins per side in the green texture.

    size: extent, m; seed: integer ≥ 0; curl: bending depth (0 = flat): the blade's edges rise
    by ``curl`` × half-width (cupping) and its ends drop by ``curl`` × half the length (arch).
    """
    _check(size, seed, curl)
    rng = np.random.default_rng([int(seed), 0x1EAF])
    half_w = rng.uniform(0.17, 0.23)                    # of the blade length 1
    alpha, beta = rng.uniform(0.5, 0.7), rng.uniform(1.0, 1.15)
    asym = rng.uniform(-0.06, 0.06)
    bend = rng.uniform(-0.12, 0.12)                     # in-plane bend of the midrib, × half-width

    s_star = (alpha - beta) / (alpha + beta)
    fmax = (1 + s_star) ** alpha * (1 - s_star) ** beta

    def prof(s):
        s = np.clip(s, -1.0, 1.0)
        return (1 + s) ** alpha * (1 - s) ** beta / fmax

    def mid(s):
        return bend * half_w * (1 - s ** 2)

    wu, wl = half_w * (1 + asym), half_w * (1 - asym)
    s = -np.cos(np.linspace(0.0, np.pi, 161))           # clustered at base and tip
    if petiole:
        pw = 0.012
        lo, hi = -1.0, s_star                           # min(wu, wl)·prof(s) = pw on the rising side
        for _ in range(60):
            m = 0.5 * (lo + hi)
            lo, hi = (m, hi) if min(wu, wl) * prof(m) < pw else (lo, m)
        s_p = hi
        s = np.concatenate([[s_p], s[s > s_p + 1e-6]])
    inner_s = s[1:-1]
    lower = np.stack([0.5 * inner_s, mid(inner_s) - wl * prof(inner_s)], axis=1)
    upper = np.stack([0.5 * inner_s, mid(inner_s) + wu * prof(inner_s)], axis=1)[::-1]
    tip = np.array([[0.5, 0.0]])
    if petiole:
        plen = 0.07 * rng.uniform(0.8, 1.2)
        x_p, z_p = 0.5 * s_p, mid(s_p)
        base = np.array([[x_p - plen, z_p + 0.7 * pw], [x_p - plen, z_p - 0.7 * pw],
                         [x_p, mid(s_p) - wl * prof(s_p)]])
        outline = np.concatenate([base, lower, tip, upper, [[x_p, mid(s_p) + wu * prof(s_p)]]])
        rib_start = np.array([x_p - plen, z_p])
    else:
        outline = np.concatenate([[[-0.5, 0.0]], lower, tip, upper])
        rib_start = np.array([-0.5, 0.0])

    flat, tris = triangulate(outline)
    x, z = flat[:, 0], flat[:, 1]
    cup, arch = curl * rng.uniform(0.8, 1.2), curl * rng.uniform(0.8, 1.2)
    zc = mid(np.clip(2 * x, -1, 1))
    height = cup * (z - zc) ** 2 / half_w - arch * 2.0 * x ** 2

    # veins, flat model coordinates
    ss = np.linspace(-1.0, 0.96, 40)
    midrib = np.concatenate([[rib_start], np.stack([0.5 * ss, mid(ss)], axis=1)])
    veins = [(midrib, 4)]
    n_sec = int(rng.integers(6, 9))
    for side, w in ((1, wu), (-1, wl)):
        for si in np.linspace(-0.75, 0.7, n_sec) + rng.uniform(-0.04, 0.04, n_sec):
            se = min(si + rng.uniform(0.2, 0.3), 0.97)
            p0 = (0.5 * si, mid(si))
            p2 = (0.5 * se, mid(se) + side * 0.88 * w * prof(se))
            p1 = (0.5 * (si + 0.3 * (se - si)), mid(si) + side * 0.6 * w * prof(se))
            veins.append((_bezier(p0, p1, p2), 2))
    uvmap = _UVMap(outline)
    tex = textures.leaf_texture(uvmap(outline), [(uvmap(p), w) for p, w in veins], rng, "green", TEXTURE_RES)
    return _assemble("leaf", flat, tris, height, uvmap, tex, size)


# ---------------------------------------------------------------------------------------------
def maple_leaf(size: float = 0.12, seed: int = 0, curl: float = 0.08, petiole: bool = True) -> Mesh:
    """A palmate maple-like leaf: 5 main lobes (the central one along +X, two lateral at about
    ±50°, two basal at about ±105°) with pointed tips, 14 coarse teeth and 64 fine serrations
    around, an optional petiole stub at −X, veins radiating from the petiole to the lobe tips
    with side branches, and a seeded autumn palette (greens, yellows, oranges, reds).

    size: extent, m; seed: integer ≥ 0; curl: bending depth (0 = flat): the blade cups by
    ``curl`` × ½ at the lobe tips across the width and arches by ``curl`` × 0.3 along x (units of
    the central lobe's length).
    """
    _check(size, seed, curl)
    rng = np.random.default_rng([int(seed), 0x3A91E])
    lat, bas = np.deg2rad(rng.uniform(45, 55)), np.deg2rad(rng.uniform(98, 112))
    ang = np.array([0.0, lat, -lat, bas, -bas]) + np.deg2rad(rng.uniform(-3, 3, 5)) * np.array([0, 1, 1, 1, 1])
    length = np.array([1.0, 0.88, 0.88, 0.52, 0.52]) * np.concatenate([[1.0], rng.uniform(0.9, 1.08, 4)])
    width = np.array([0.76, 0.72, 0.72, 0.58, 0.58]) * rng.uniform(0.95, 1.05, 5)
    floor = 0.22
    amp_fine, amp_coarse = rng.uniform(0.035, 0.05), rng.uniform(0.08, 0.12)
    n = 1024
    shift_f, shift_c = int(rng.integers(16)), int(rng.integers(73))

    def lobes(theta):
        phi = np.abs((theta[:, None] - ang[None, :] + np.pi) % (2 * np.pi) - np.pi)
        r = length[None, :] * np.clip(1 - phi / width[None, :], 0.0, None) ** 0.75
        return np.maximum(r.max(axis=1), floor)

    def leaf_r(theta, index):
        r = lobes(theta)
        on_lobe = np.clip((r - floor) / (1 - floor), 0.0, 1.0)
        tri_f = 1 - 2 * np.abs(((index + shift_f) / 16.0) % 1.0 - 0.5)        # 64 fine teeth
        tri_c = 1 - 2 * np.abs(((index + shift_c) / (n / 14.0)) % 1.0 - 0.5)  # 14 coarse teeth
        return r * (1 + on_lobe * (amp_fine * tri_f + amp_coarse * tri_c ** 2))

    index = np.arange(n, dtype=np.float64)
    theta = 2 * np.pi * index / n
    r = leaf_r(theta, index)
    extra = np.empty((0, 2))
    if petiole:
        plen, pw = floor + 0.2 * rng.uniform(0.8, 1.2), 0.025
        c = np.cos(theta)
        with np.errstate(divide="ignore"):
            rp = np.where(c < 0, np.minimum(plen / np.abs(c), pw / np.maximum(np.abs(np.sin(theta)), 1e-12)), 0.0)
        r = np.maximum(r, rp)
        corner = math.atan2(pw, plen)
        extra_t = np.array([np.pi - corner, np.pi + corner])
        extra = np.stack([np.full(2, math.hypot(plen, pw)), extra_t], axis=1)
    pts_t = np.concatenate([theta, extra[:, 1]])
    pts_r = np.concatenate([r, extra[:, 0]])
    order = np.argsort(pts_t, kind="stable")
    pts_t, pts_r = pts_t[order], pts_r[order]
    outline = np.stack([pts_r * np.cos(pts_t), pts_r * np.sin(pts_t)], axis=1)

    flat, tris = triangulate(outline)
    x, z = flat[:, 0], flat[:, 1]
    k = curl * rng.uniform(0.8, 1.2)
    height = k * (0.5 * z ** 2 - 0.3 * x ** 2)

    # veins: primaries to the lobe tips, side branches marching out to 92 % of the outline
    def outline_r(q):
        t = np.arctan2(q[:, 1], q[:, 0]) % (2 * np.pi)
        return leaf_r(t, t / (2 * np.pi) * n)

    veins = []
    if petiole:
        veins.append((np.array([[-(floor + 0.15), 0.0], [0.0, 0.0]]), 4))
    for a, ell in zip(ang, length):
        d = np.array([math.cos(a), math.sin(a)])
        veins.append((np.array([[0.0, 0.0], 0.94 * ell * d]), 3 if ell > 0.6 else 2))
        for f in (0.3, 0.5, 0.7):
            for sgn in (1, -1):
                b = a + sgn * np.deg2rad(rng.uniform(35, 50))
                e = np.array([math.cos(b), math.sin(b)])
                lam = np.linspace(0.0, 1.0, 60)[:, None]
                q = f * ell * d + lam * e
                inside = np.linalg.norm(q, axis=1) < 0.92 * outline_r(q)
                stop = int(np.argmin(inside)) if not inside.all() else len(q)
                if stop >= 3:
                    veins.append((q[:stop], 1.5))
    uvmap = _UVMap(outline)
    tex = textures.leaf_texture(uvmap(outline), [(uvmap(p), w) for p, w in veins], rng, "maple", TEXTURE_RES)
    return _assemble("maple", flat, tris, height, uvmap, tex, size)


# ---------------------------------------------------------------------------------------------
def feather(size: float = 0.12, seed: int = 0, curl: float = 0.12) -> Mesh:
    """A contour feather along +X: a tapered rachis (bare calamus at the base, 0.12–0.18 of the
    length), a narrow leading vane (+Z) and a 1.6–2.2× wider trailing vane (−Z) with a rounded
    tip, a slightly ragged edge and 2–4 splits per vane; barbs as fine oblique lines in a white,
    grey or barred brown texture.  The rachis edges are kept as mesh edges.

    size: extent, m; seed: integer ≥ 0; curl: bending depth (0 = flat): the rachis arches up by
    ``curl`` × ½ the length in the middle and the vanes droop by ``curl`` × 0.8 × (distance)²
    (units of the length).
    """
    _check(size, seed, curl)
    rng = np.random.default_rng([int(seed), 0xFEA7])
    x_v = rng.uniform(0.12, 0.18)
    w_a = 0.08 * rng.uniform(0.85, 1.15)
    w_b = w_a * rng.uniform(1.6, 2.2)
    rw0 = 0.012

    def rw(x):
        return rw0 * (1 - 0.85 * np.asarray(x))

    tmax = (0.6 / 2.6) ** (1 / 4)                       # argmax of t^0.6 (1 − t⁴)^0.5
    pmax = tmax ** 0.6 * (1 - tmax ** 4) ** 0.5

    def prof(t):
        t = np.clip(t, 0.0, 1.0)
        return t ** 0.6 * (1 - t ** 4) ** 0.5 / pmax

    def ragged(t, notches):
        smooth = np.interp(t, np.linspace(0, 1, 25), rng_jit.uniform(-1, 1, 25)) * 0.04
        cut = np.zeros_like(t)
        for tk, dk in notches:
            # a split between barbs: deepest at tk, closing slowly towards the base (the barbs
            # run obliquely to the tip) and quickly towards the tip
            ramp = np.where(t <= tk, 1 - (tk - t) / 0.035, 1 - (t - tk) / 0.004)
            cut = np.maximum(cut, dk * np.clip(ramp, 0.0, None))
        return np.clip(1 + smooth - cut, 0.5, 1.1)

    notch_sets = []
    for _ in range(2):
        m = int(rng.integers(2, 5))
        notch_sets.append(list(zip(rng.uniform(0.2, 0.9, m), rng.uniform(0.15, 0.45, m))))
    rng_jit = np.random.default_rng(rng.integers(2 ** 63))
    t = np.sort(np.unique(np.concatenate([0.5 - 0.5 * np.cos(np.linspace(0, np.pi, 221)),
                                          [tk + e for ns in notch_sets for tk, _ in ns for e in (0.0, 0.004)]])))
    xs = x_v + (1 - x_v) * t
    z_up = rw(xs) + w_a * prof(t) * ragged(t, notch_sets[0])
    z_lo = -(rw(xs) + w_b * prof(t) * ragged(t, notch_sets[1]))
    xc = np.linspace(0.0, x_v, 12)[:-1]                # calamus, bare rachis
    outline = np.concatenate([
        np.stack([xc, -rw(xc)], axis=1),
        np.stack([xs, z_lo], axis=1),
        np.stack([xs, z_up], axis=1)[::-1],
        np.stack([xc, rw(xc)], axis=1)[::-1],
    ])
    x_end = x_v + (1 - x_v) * 0.97
    xr = xs[(xs >= x_v) & (xs <= x_end)]
    rachis_up = np.stack([xr, rw(xr)], axis=1)
    rachis_lo = np.stack([xr, -rw(xr)], axis=1)
    flat, tris = triangulate(outline, inner=[rachis_up[1:], rachis_lo[1:]])
    x, z = flat[:, 0], flat[:, 1]
    k_arch, k_droop = curl * rng.uniform(0.8, 1.2), curl * rng.uniform(0.8, 1.2)
    height = k_arch * 0.5 * (1 - (2 * x - 1) ** 2) - k_droop * 0.8 * z ** 2

    # texture geometry: rachis strip polygon and barbs (origin on the rachis edge, oblique to the tip)
    x_tip = np.linspace(0.0, 1.0, 60)
    rachis_poly = np.concatenate([np.stack([x_tip, -rw(x_tip)], axis=1),
                                  np.stack([x_tip, rw(x_tip)], axis=1)[::-1]])
    uvmap = _UVMap(outline)
    spacing = 2.5 * uvmap.span[0] / TEXTURE_RES
    barbs = []
    for side, w in ((1, w_a), (-1, w_b)):
        for xb in np.arange(x_v, 1.0, spacing):
            frac = (xb - x_v) / (1 - x_v)
            phi = np.deg2rad(55 - 30 * frac + rng.uniform(-3, 3))
            d = np.array([math.cos(phi), side * math.sin(phi)])
            p0 = np.array([xb, side * rw(xb)])
            barbs.append((uvmap(np.stack([p0, p0 + 2.2 * w / math.sin(phi) * d])), side))
    tex = textures.feather_texture(uvmap(outline), uvmap(rachis_poly), barbs, rng, TEXTURE_RES)
    return _assemble("feather", flat, tris, height, uvmap, tex, size)
