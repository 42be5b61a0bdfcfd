"""Fixed-radius neighbour search with cell lists, built in Numba.

The interaction sums of Appendix B run over particles within the kernel
support; the paper notes that with a spatial data structure their number
grows linearly with the particle count. This module bins particles into box
cells (sides ``h_support / 4`` along x, ``h_support`` along y and z, larger
for very sparse clouds) with a counting sort (stable, so each cell holds its
particles in index order) and keeps a copy of the positions in that cell
order, so the candidates of one row of cells (along x) are contiguous in
memory.

For each query particle ``i`` only the cells that can hold a point within
``h_support`` are scanned: the rows ``(y, z)`` whose distance to ``x_i`` in
``y, z`` is below ``h_support``, and in each row the contiguous run of cells
over ``x_i +- sqrt(h_support^2 - d_yz^2)``. The queries are split into one
contiguous block per thread; a cheap bound pass (run lengths only) sizes one
buffer segment per block, one scan pass writes each block's ``j`` there, and a
compaction copies the blocks in order. The result does not depend on the
number of threads. No pair is tested outside the scanned cells, so the cost
is O(n * neighbours), never O(n^2).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

#: Cell sides along x, y, z as fractions of ``h_support`` (before any growth for sparse
#: clouds): thin cells along x let each row's run be clipped closely to the sphere, while
#: full-width cells along y, z keep the rows few (at most 9).
_CELL_FRACTION = (0.25, 1.0, 1.0)


@njit(cache=True)
def _extent(x):
    """Per-axis minimum and maximum of ``x`` and ``max |x|`` (NaN if any entry is NaN or
    infinite), in one pass."""
    lo = x[0].copy()
    hi = x[0].copy()
    amax = 0.0
    bad = False
    for i in range(x.shape[0]):
        for d in range(3):
            c = x[i, d]
            bad |= not np.isfinite(c)
            lo[d] = min(lo[d], c)
            hi[d] = max(hi[d], c)
            amax = max(amax, abs(c))
    return lo, hi, np.nan if bad else amax


@njit(cache=True)
def _bin(x, lo, cs, dims):
    """Cell of each particle, cell start offsets, cell-ordered indices and positions."""
    n = x.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    ncell = nx * ny * nz
    cid = np.empty(n, dtype=np.int64)
    starts = np.zeros(ncell + 1, dtype=np.int64)
    for i in range(n):
        cx = min(int((x[i, 0] - lo[0]) / cs[0]), nx - 1)
        cy = min(int((x[i, 1] - lo[1]) / cs[1]), ny - 1)
        cz = min(int((x[i, 2] - lo[2]) / cs[2]), nz - 1)
        c = (cz * ny + cy) * nx + cx
        cid[i] = c
        starts[c + 1] += 1
    for c in range(ncell):
        starts[c + 1] += starts[c]
    pos = starts[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    xs = np.empty((n, 3))
    for i in range(n):
        s = pos[cid[i]]
        pos[cid[i]] = s + 1
        order[s] = i
        xs[s, 0] = x[i, 0]
        xs[s, 1] = x[i, 1]
        xs[s, 2] = x[i, 2]
    return starts, order, xs


@njit(cache=True, inline="always")
def _cell_range(c, r, cs, nd):
    """Cells ``a..b`` (clamped to ``0..nd-1``) overlapping ``[c - r, c + r]``; ``c`` relative to ``lo``."""
    a = int(math.floor((c - r) / cs))
    b = int(math.floor((c + r) / cs))
    return max(a, 0), min(b, nd - 1)


@njit(cache=True, inline="always")
def _gap(c, k, cs, nd):
    """Distance from ``c`` (relative to ``lo``) to cell ``k`` of ``0..nd-1`` along one axis
    (the first and last cells extend to infinity, as :func:`_bin` clamps into them)."""
    g = 0.0
    if k > 0 and c < k * cs:
        g = k * cs - c
    elif k < nd - 1 and c > (k + 1) * cs:
        g = c - (k + 1) * cs
    return g


@njit(cache=True, inline="always")
def _query(i, x, lo, cs, dims, starts, order, xs, r, r2, slack, buf, w, fill):
    """Scan the cells around particle ``i``. ``fill``: write each ``j > i`` within ``r`` to
    ``buf[w:]`` and return their count; else return the number of candidates (a bound)."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    xi0 = x[i, 0]
    xi1 = x[i, 1]
    xi2 = x[i, 2]
    c0 = xi0 - lo[0]
    c1 = xi1 - lo[1]
    c2 = xi2 - lo[2]
    rs = r + slack
    za, zb = _cell_range(c2, rs, cs[2], nz)
    ya, yb = _cell_range(c1, rs, cs[1], ny)
    k = 0
    for zz in range(za, zb + 1):
        gz = max(_gap(c2, zz, cs[2], nz) - slack, 0.0)
        for yy in range(ya, yb + 1):
            gy = max(_gap(c1, yy, cs[1], ny) - slack, 0.0)
            g2 = gy * gy + gz * gz
            if g2 >= r2:
                continue
            xa, xb = _cell_range(c0, math.sqrt(r2 - g2) + slack, cs[0], nx)
            row = (zz * ny + yy) * nx
            s0 = starts[row + xa]
            s1 = starts[row + xb + 1]
            if not fill:
                k += s1 - s0
                continue
            for s in range(s0, s1):
                # branch-free: always store, advance only on a hit
                j = order[s]
                d0 = xi0 - xs[s, 0]
                d1 = xi1 - xs[s, 1]
                d2 = xi2 - xs[s, 2]
                buf[w + k] = j
                k += (j > i) & (d0 * d0 + d1 * d1 + d2 * d2 < r2)
    return k


@njit(parallel=True, cache=True)
def _search(x, nq, lo, cs, dims, starts, order, xs, r, slack, nblock):
    """Pairs of queries ``0..nq-1`` in ``nblock`` contiguous blocks: bound pass, scan pass
    into each block's buffer segment, compaction in block order."""
    r2 = r * r
    # np.empty, not np.zeros: that would be one more parallel loop
    bound = np.empty(nblock + 1, dtype=np.int64)
    bound[0] = 0
    dummy = np.empty(0, dtype=np.int64)
    for b in prange(nblock):
        k = 0
        for i in range(b * nq // nblock, (b + 1) * nq // nblock):
            k += _query(i, x, lo, cs, dims, starts, order, xs, r, r2, slack, dummy, 0, False)
        bound[b + 1] = k
    for b in range(nblock):
        bound[b + 1] += bound[b]
    buf = np.empty(bound[nblock], dtype=np.int64)
    counts = np.empty(nq, dtype=np.int64)
    found = np.empty(nblock + 1, dtype=np.int64)
    found[0] = 0
    for b in prange(nblock):
        w = bound[b]
        for i in range(b * nq // nblock, (b + 1) * nq // nblock):
            k = _query(i, x, lo, cs, dims, starts, order, xs, r, r2, slack, buf, w, True)
            counts[i] = k
            w += k
        found[b + 1] = w - bound[b]
    for b in range(nblock):
        found[b + 1] += found[b]
    total = found[nblock]
    pi = np.empty(total, dtype=np.int64)
    pj = np.empty(total, dtype=np.int64)
    for b in prange(nblock):
        o = found[b]
        src = bound[b]
        for t in range(found[b + 1] - found[b]):
            pj[o + t] = buf[src + t]
        for i in range(b * nq // nblock, (b + 1) * nq // nblock):
            for t in range(counts[i]):
                pi[o + t] = i
            o += counts[i]
    return pi, pj


def neighbour_pairs(x, h_support, max_cells_per_particle: int = 8, n_query=None):
    """All pairs ``(i, j)``, ``i < j``, with ``|x_i - x_j| < h_support``, each exactly once.

    Parameters
    ----------
    x : (n, 3) float array, metres; particle positions.
    h_support : float, metres; interaction radius (the kernel support ``2 h``).
    max_cells_per_particle : cap on the dense cell grid size relative to ``n``;
        for very sparse clouds the cells grow beyond their sides
        ``h_support * _CELL_FRACTION`` (still correct, only more candidates
        are tested).
    n_query : if given, only pairs with ``i < n_query`` are returned (used to
        skip pairs between wall mirror particles, which are stored last).

    Returns
    -------
    (i, j) : two (n_pairs,) int64 arrays, sorted by ``i``; for each ``i`` the
    ``j`` follow the cell order (by cell, then by index).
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
    lo, hi, amax = _extent(x)
    if not np.isfinite(amax):
        raise ValueError("neighbour_pairs: positions contain NaN or infinity")
    nq = n if n_query is None else int(n_query)
    if not 0 <= nq <= n:
        raise ValueError(f"neighbour_pairs: n_query must be in 0..{n}, got {n_query!r}")
    ext = hi - lo
    cs = r * np.asarray(_CELL_FRACTION, dtype=np.float64)
    limit = max(64, max_cells_per_particle * n)
    while np.prod(np.floor(ext / cs) + 1.0) > limit:
        cs *= 1.25
    dims = (np.floor(ext / cs).astype(np.int64) + 1)
    starts, order, xs = _bin(x, lo, cs, dims)
    # widens every cell test by far more than the rounding of the coordinate arithmetic
    slack = 1e-9 * (r + amax + float(ext.max()))
    nblock = max(1, min(numba.get_num_threads(), nq))
    return _search(x, nq, lo, cs, dims, starts, order, xs, r, slack, nblock)
