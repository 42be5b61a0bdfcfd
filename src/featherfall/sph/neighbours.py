"""Fixed-radius neighbour search with cell lists, built in Numba.

The interaction sums of Appendix B run over particles within the kernel
support; the paper notes that with a spatial data structure their number
grows linearly with the particle count. This module bins particles into cubic
cells of side ``>= h_support``, sorts them by cell, and scans the 27 cells
around each particle, in parallel over particles (count pass, prefix sum,
fill pass). No pair is ever tested outside those 27 cells, so the cost is
O(n * neighbours), never O(n^2).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True)
def _bin(x, lo, cs, dims):
    n = x.shape[0]
    cid = np.empty(n, dtype=np.int64)
    for i in range(n):
        cx = min(int((x[i, 0] - lo[0]) / cs), dims[0] - 1)
        cy = min(int((x[i, 1] - lo[1]) / cs), dims[1] - 1)
        cz = min(int((x[i, 2] - lo[2]) / cs), dims[2] - 1)
        cid[i] = (cz * dims[1] + cy) * dims[0] + cx
    order = np.argsort(cid, kind="mergesort")
    ncell = dims[0] * dims[1] * dims[2]
    starts = np.zeros(ncell + 1, dtype=np.int64)
    for i in range(n):
        starts[cid[i] + 1] += 1
    for c in range(ncell):
        starts[c + 1] += starts[c]
    return cid, order, starts


@njit(parallel=True, cache=True)
def _scan(x, nq, cid, order, starts, dims, r2max, offsets, out_i, out_j, fill):
    n = nq
    nx, ny, nz = dims[0], dims[1], dims[2]
    counts = np.zeros(n, dtype=np.int64)
    for i in prange(n):
        c = cid[i]
        cx = c % nx
        cy = (c // nx) % ny
        cz = c // (nx * ny)
        k = 0
        for dz in range(-1, 2):
            zz = cz + dz
            if zz < 0 or zz >= nz:
                continue
            for dy in range(-1, 2):
                yy = cy + dy
                if yy < 0 or yy >= ny:
                    continue
                for dxc in range(-1, 2):
                    xx = cx + dxc
                    if xx < 0 or xx >= nx:
                        continue
                    cc = (zz * ny + yy) * nx + xx
                    for s in range(starts[cc], starts[cc + 1]):
                        j = order[s]
                        if j <= i:
                            continue
                        d0 = x[i, 0] - x[j, 0]
                        d1 = x[i, 1] - x[j, 1]
                        d2 = x[i, 2] - x[j, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 < r2max:
                            if fill:
                                out_i[offsets[i] + k] = i
                                out_j[offsets[i] + k] = j
                            k += 1
        counts[i] = k
    return counts


def neighbour_pairs(x, h_support, max_cells_per_particle: int = 8, n_query=None):
    """All pairs ``(i, j)``, ``i < j``, with ``|x_i - x_j| < h_support``, each exactly once.

    Parameters
    ----------
    x : (n, 3) float array, metres; particle positions.
    h_support : float, metres; interaction radius (the kernel support ``2 h``).
    max_cells_per_particle : cap on the dense cell grid size relative to ``n``;
        for very sparse clouds the cell side grows beyond ``h_support``
        (still correct, only more candidates are tested).
    n_query : if given, only pairs with ``i < n_query`` are returned (used to
        skip pairs between wall mirror particles, which are stored last).

    Returns
    -------
    (i, j) : two (n_pairs,) int64 arrays, sorted by ``i``.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"neighbour_pairs: x must have shape (n, 3), got {x.shape}")
    r = float(h_support)
    if not np.isfinite(r) or r <= 0:
        raise ValueError(f"neighbour_pairs: h_support must be a finite positive length, got {h_support!r}")
    n = x.shape[0]
    if n < 2 or n_query == 0:
        e = np.empty(0, dtype=np.int64)
        return e, e.copy()
    if not np.all(np.isfinite(x)):
        raise ValueError("neighbour_pairs: positions contain NaN or infinity")
    lo = x.min(axis=0)
    ext = x.max(axis=0) - lo
    cs = r
    limit = max(64, max_cells_per_particle * n)
    while np.prod(np.floor(ext / cs) + 1.0) > limit:
        cs *= 1.25
    dims = (np.floor(ext / cs).astype(np.int64) + 1)
    cid, order, starts = _bin(x, lo, cs, dims)
    nq = n if n_query is None else int(n_query)
    if not 0 <= nq <= n:
        raise ValueError(f"neighbour_pairs: n_query must be in 0..{n}, got {n_query!r}")
    dummy = np.empty(0, dtype=np.int64)
    counts = _scan(x, nq, cid, order, starts, dims, r * r, dummy, dummy, dummy, False)
    offsets = np.zeros(nq, dtype=np.int64)
    np.cumsum(counts[:-1], out=offsets[1:])
    total = int(counts.sum())
    pi = np.empty(total, dtype=np.int64)
    pj = np.empty(total, dtype=np.int64)
    _scan(x, nq, cid, order, starts, dims, r * r, offsets, pi, pj, True)
    return pi, pj
