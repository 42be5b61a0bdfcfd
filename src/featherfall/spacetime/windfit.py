"""The nonparametric wind field of the optimisation's force field (§5: "a hybrid
representation of the force field, parametric vortex fields plus a nonparametric wind field,
which is required to have smooth direction and magnitude throughout the 4D spacetime").

Representation: accelerations (m/s²) on a regular spacetime lattice — ``nodes`` per axis over
the domain and one time node every ``frames_per_node`` frames — interpolated linearly in each of
x, y, z and t (a tensor-product hat basis, so the field is continuous in space and time and
exactly zero-cost to evaluate).  Smoothness is asked of it by a penalty on second differences
along all four axes.

Fit: given the forces F a motion needs beyond SPH, gravity and the vortices (``estimate_forces``
minus the vortex field), the lattice values minimise

    Σ_{particles i, frames j} |F_iʲ − w(x_iʲ⁻¹, t_{j−1})|² + λ |D c|²

— the first-order change of E_v when w is added to the predictor (E_v ≈ Δt² Σ |F − w|²), every
particle weighted alike as E_v weighs them, D the second differences.  The normal matrix couples
each lattice value only with its 3⁴ = 81 lattice neighbours, so it is accumulated sample by
sample into a band of 81 diagonals by a Numba loop (written by hand: SciPy would build a
design matrix of all 16 × frames × particles weights first, ~0.2 GB at paper scale) and the
symmetric positive definite system is solved by Jacobi-preconditioned conjugate gradients for the
three components together (``_block_cg``), to a relative residual of 1e-6; a direct
factorisation of this 4-D lattice fills in far too much.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
import scipy.sparse as sp


@dataclass
class WindGrid:
    """Lattice accelerations ``values`` (time nodes, nx, ny, nz, 3) over ``lower``..``upper``
    (metres) and times ``t_nodes`` (seconds, uniform)."""

    lower: np.ndarray
    upper: np.ndarray
    t_nodes: np.ndarray
    values: np.ndarray

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.values.shape[:4]

    def weights(self, points: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Flat lattice indices (n, 16) and weights (n, 16) of the hat basis at points, time t."""
        nt, nx, ny, nz = self.shape
        dims = np.array([nx, ny, nz])
        u = (np.asarray(points, float) - self.lower) / (self.upper - self.lower) * (dims - 1)
        u = np.clip(u, 0.0, dims - 1 - 1e-12)
        i0 = np.floor(u).astype(np.int64)
        f = u - i0
        if nt > 1:
            s = (t - self.t_nodes[0]) / (self.t_nodes[1] - self.t_nodes[0])
            s = min(max(s, 0.0), nt - 1 - 1e-12)
        else:
            s = 0.0
        k0 = int(np.floor(s))
        ft = s - k0
        idx, wts = [], []
        for dt_, wt in ((0, 1.0 - ft), (1, ft)):
            kk = min(k0 + dt_, nt - 1)
            for dx in (0, 1):
                for dy in (0, 1):
                    for dz in (0, 1):
                        w = wt * np.where(dx, f[:, 0], 1 - f[:, 0]) * np.where(dy, f[:, 1], 1 - f[:, 1]) \
                            * np.where(dz, f[:, 2], 1 - f[:, 2])
                        ix = np.minimum(i0[:, 0] + dx, nx - 1)
                        iy = np.minimum(i0[:, 1] + dy, ny - 1)
                        iz = np.minimum(i0[:, 2] + dz, nz - 1)
                        idx.append(((kk * nx + ix) * ny + iy) * nz + iz)
                        wts.append(w)
        return np.stack(idx, axis=1), np.stack(wts, axis=1)

    def evaluate(self, points: np.ndarray, t: float) -> np.ndarray:
        """(n, 3) metres → (n, 3) m/s² at time t (clamped to the lattice outside it)."""
        idx, w = self.weights(points, t)
        flat = self.values.reshape(-1, 3)
        return np.einsum("nk,nkd->nd", w, flat[idx])

    def to_dict(self) -> dict:
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist(), "t_nodes": self.t_nodes.tolist(),
                "shape": list(self.values.shape), "rms": float(np.sqrt(np.mean(self.values ** 2))),
                "max": float(np.max(np.linalg.norm(self.values, axis=-1), initial=0.0))}


def _second_differences(shape: tuple[int, ...]) -> sp.csr_matrix:
    """Stacked second-difference operators along every axis of a lattice of ``shape``."""
    n = int(np.prod(shape))
    blocks = []
    for axis, m in enumerate(shape):
        if m < 3:
            continue
        d = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(m - 2, m))
        ops = [sp.identity(s, format="csr") for s in shape]
        ops[axis] = d
        op = ops[0]
        for o in ops[1:]:
            op = sp.kron(op, o, format="csr")
        blocks.append(op)
    return sp.vstack(blocks, format="csr") if blocks else sp.csr_matrix((0, n))


def _corner_codes() -> np.ndarray:
    """(16, 16) offset codes of the hat basis's corner pairs: corner ``a = 8 t + 4 x + 2 y + z``
    (the order of :meth:`WindGrid.weights`), code of (a, b) = Σ_axis (b_axis − a_axis + 1) 3^k.
    Corners never coincide: ``weights`` clips the lattice coordinates below the last node, so a
    sample's corners are always the 16 distinct nodes of its cell."""
    bits = np.array([[(c >> 3) & 1, (c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(16)])
    diff = bits[None, :, :] - bits[:, None, :] + 1
    return (diff @ np.array([27, 9, 3, 1])).astype(np.int64)


@nb.njit(cache=True)
def _accumulate(idx, w, f, codes, band, rhs):
    """band[c, o] += w_a w_b for every sample's corner pair (a, b), o = codes[a, b] the 3⁴ offset
    code of b − a (each lattice index offset in −1..1); rhs[c] += w_a f."""
    ns, nk = idx.shape
    for s in range(ns):
        for a in range(nk):
            ia = idx[s, a]
            wa = w[s, a]
            if wa == 0.0:
                continue
            for d in range(3):
                rhs[ia, d] += wa * f[s, d]
            for b in range(nk):
                band[ia, codes[a, b]] += wa * w[s, b]


def _band_matrix(band: np.ndarray, shape: tuple[int, ...]) -> sp.csr_matrix:
    """The (ncoef, ncoef) sparse matrix of a band of 81 lattice-offset diagonals: entry (c, code)
    sits in column c + (the flat offset of the code), since a lattice offset is a fixed flat one.
    Built as CSR directly, 81 slots a row (a slot whose column falls off the lattice holds 0,
    since no sample has a corner there), then the zeros dropped."""
    ncoef = band.shape[0]
    strides = np.array([int(np.prod(shape[k + 1:])) for k in range(4)])
    codes = np.arange(81)
    offsets = (np.stack([(codes // 27) % 3, (codes // 9) % 3, (codes // 3) % 3, codes % 3], axis=1) - 1) @ strides
    cols = np.clip(np.arange(ncoef)[:, None] + offsets[None, :], 0, max(ncoef - 1, 0))
    m = sp.csr_matrix((np.array(band, dtype=np.float64).ravel(), cols.ravel(), np.arange(0, 81 * ncoef + 1, 81)),
                      shape=(ncoef, ncoef))
    m.eliminate_zeros()
    return m


def _block_cg(terms: list, B: np.ndarray, rtol: float, maxiter: int, x0: np.ndarray | None = None) -> np.ndarray:
    """Jacobi-preconditioned conjugate gradients for (Σ terms) X = B on the columns of B at once
    (one recursion per column, one sparse product with all columns per iteration: each matrix is
    read once for the three components, which SciPy's single right-hand side ``cg`` cannot do;
    the sum is applied term by term, since adding the band and the penalty matrices costs more
    than all the products).  Stops when every column's residual is below ``rtol`` times its
    right-hand side's norm.  ``x0``: the starting guess (zeros if None)."""
    dinv = 1.0 / sum(t.diagonal() for t in terms)
    if x0 is None:
        X, R = np.zeros_like(B), B.copy()
    else:
        X = np.array(x0, dtype=np.float64).reshape(B.shape)
        R = B - terms[0] @ X
        for t in terms[1:]:
            R -= t @ X
    Z = dinv[:, None] * R
    P = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    target = rtol * np.linalg.norm(B, axis=0)
    for _ in range(maxiter):
        if np.all(np.linalg.norm(R, axis=0) <= target):
            break
        Q = terms[0] @ P
        for t in terms[1:]:
            Q += t @ P
        pq = np.einsum("ij,ij->j", P, Q)
        alpha = np.divide(rz, pq, out=np.zeros_like(rz), where=pq > 0)
        X += alpha * P
        R -= alpha * Q
        Z = dinv[:, None] * R
        rz_new = np.einsum("ij,ij->j", R, Z)
        beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
        P = Z + beta * P
        rz = rz_new
    return X


def fit_wind(X: np.ndarray, forces: np.ndarray, dt: float, domain, *, nodes: int = 5, frames_per_node: int = 10,
             smoothness: float = 0.1, rtol: float = 1e-6, initial: WindGrid | None = None) -> WindGrid:
    """Fit the lattice to forces (frames, n, 3) m/s² needed at frames j ≥ 1, sampled at the
    positions of frame j − 1 (the predictor holds the field of frame j − 1 → j).  ``smoothness``:
    λ relative to the mean diagonal of the data's normal matrix.  ``rtol``: the solve's relative
    residual (1e-6: the letters scene's field then differs from a 1e-10 solve by 2e-4 of its
    largest value, in 185 iterations instead of 360).  ``initial``: a field to start the solve
    from (the previous pass's, when its lattice is the same), so a refit after a small change of
    the motion takes fewer iterations."""
    lo, hi = (np.asarray(a, float) for a in domain)
    F = len(X)
    nt = max(2, int(np.ceil((F - 1) / frames_per_node)) + 1)
    t_nodes = np.linspace(0.0, (F - 1) * dt, nt)
    shape = (nt, nodes, nodes, nodes)
    grid = WindGrid(lo, hi, t_nodes, np.zeros(shape + (3,)))
    ncoef = int(np.prod(shape))
    codes = _corner_codes()
    band = np.zeros((ncoef, 81))
    rhs = np.zeros((ncoef, 3))
    for j in range(1, F):
        idx, w = grid.weights(X[j - 1], (j - 1) * dt)
        _accumulate(np.ascontiguousarray(idx), np.ascontiguousarray(w), np.ascontiguousarray(forces[j], dtype=float),
                    codes, band, rhs)
    AtA = _band_matrix(band, shape)
    diag = AtA.diagonal()
    lam = smoothness * (float(diag.mean()) if diag.size and diag.mean() > 0 else 1.0)
    D = _second_differences(shape)
    penalty = (lam * (D.T @ D) + 1e-6 * lam * sp.identity(ncoef)).tocsr()
    x0 = None
    if initial is not None and initial.values.shape == shape + (3,) and np.allclose(initial.t_nodes, t_nodes) \
            and np.allclose(initial.lower, lo) and np.allclose(initial.upper, hi):
        x0 = initial.values.reshape(ncoef, 3)
    values = _block_cg([AtA, penalty], rhs, rtol=rtol, maxiter=2000, x0=x0) if np.any(rhs) \
        else np.zeros((ncoef, 3))
    grid.values = values.reshape(shape + (3,))
    return grid
