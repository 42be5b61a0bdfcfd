"""Cost terms of the spacetime optimisation (§5, Eq. 2–4), each named, valued and
differentiated on its own, then combined with weights (E = c1 E_x + c2 E_v + c3 E_c).

Variables: positions X and velocities V of all particles at all frames, arrays of shape
(frames, particles, 3) in metres and m/s.  A *predictor* maps frame j−1 to frame j
(the SPH step of §5: x̃ʲ, ṽʲ = P(xʲ⁻¹, vʲ⁻¹)) and supplies the vector–Jacobian product
needed for exact gradients; any predictor with that interface plugs in.

* E_x = Σ_ij |x̃ᵢʲ − xᵢʲ|²,  E_v = Σ_ij |ṽᵢʲ − vᵢʲ|²  (Eq. 3), over frames j ≥ 1.
* E_c = Σ_ij c31 |vᵢʲ − mean_{k∈Nᵢʲ} vₖʲ|² + c32 |vᵢʲ − mean_{0<|k−j|≤w} vᵢᵏ|²  (Eq. 4).
  The temporal mean is over the 2w neighbouring frames of the same particle (the paper's sum
  from j−w to j+w over 2w reads as excluding frame j itself); near the ends the window shrinks
  symmetrically, so a constant acceleration costs nothing.  Neighbour sets Nᵢʲ are held fixed while a gradient is evaluated (they change only
  when particles cross the neighbourhood radius, where E_c is not differentiable) and are
  rebuilt between iterations by the optimiser.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numba as nb
import numpy as np
import scipy.sparse as sp


class Predictor(Protocol):
    """One frame of the dynamics: (x, v) at frame j−1 -> (x̃, ṽ) at frame j, and its VJP."""

    def __call__(self, x: np.ndarray, v: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]: ...

    def vjp(self, x: np.ndarray, v: np.ndarray, frame: int, gx: np.ndarray, gv: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
        """(∂x̃/∂x)ᵀ gx + (∂ṽ/∂x)ᵀ gv and (∂x̃/∂v)ᵀ gx + (∂ṽ/∂v)ᵀ gv, each (n, 3)."""
        ...


@dataclass
class TermValue:
    """Value of one term and its gradient with respect to X and V."""

    name: str
    value: float
    grad_x: np.ndarray
    grad_v: np.ndarray


def dynamics_terms(X: np.ndarray, V: np.ndarray, predictor: Predictor) -> tuple[TermValue, TermValue]:
    """E_x and E_v (Eq. 3) with exact gradients through the predictor."""
    F = X.shape[0]
    ex = ev = 0.0
    gxx, gxv = np.zeros_like(X), np.zeros_like(V)  # gradients of E_x
    gvx, gvv = np.zeros_like(X), np.zeros_like(V)  # gradients of E_v
    for j in range(1, F):
        xt, vt = predictor(X[j - 1], V[j - 1], j)
        rx, rv = xt - X[j], vt - V[j]
        ex += float(np.sum(rx * rx))
        ev += float(np.sum(rv * rv))
        gxx[j] -= 2 * rx
        gvv[j] -= 2 * rv
        a, b = predictor.vjp(X[j - 1], V[j - 1], j, 2 * rx, np.zeros_like(rv))
        gxx[j - 1] += a
        gxv[j - 1] += b
        a, b = predictor.vjp(X[j - 1], V[j - 1], j, np.zeros_like(rx), 2 * rv)
        gvx[j - 1] += a
        gvv[j - 1] += b
    return TermValue("E_x", ex, gxx, gxv), TermValue("E_v", ev, gvx, gvv)


def spatial_mean_operator(neighbours: list[np.ndarray], n: int) -> sp.csr_matrix:
    """Row-normalised adjacency (n, n): row i averages the particles listed in neighbours[i]
    (an empty list gives a zero row: the particle has no spatial term)."""
    rows, cols, vals = [], [], []
    for i, near in enumerate(neighbours):
        near = np.asarray(near, int)
        near = near[near != i]
        if len(near):
            rows.append(np.full(len(near), i))
            cols.append(near)
            vals.append(np.full(len(near), 1.0 / len(near)))
    if not rows:
        return sp.csr_matrix((n, n))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


@nb.njit(cache=True)
def _row_normalised_csr(pi, pj, n):
    """CSR arrays (data, indices, indptr) of the (n, n) operator whose row i averages i's partners
    among the unordered pairs (pi, pj): both directions of every pair (columns in pair order, not sorted)."""
    count = np.zeros(n, dtype=np.int64)
    for k in range(pi.shape[0]):
        count[pi[k]] += 1
        count[pj[k]] += 1
    indptr = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        indptr[i + 1] = indptr[i] + count[i]
    indices = np.empty(indptr[n], dtype=np.int64)
    fill = indptr[:n].copy()
    for k in range(pi.shape[0]):
        i, j = pi[k], pj[k]
        indices[fill[i]] = j
        fill[i] += 1
        indices[fill[j]] = i
        fill[j] += 1
    data = np.empty(indptr[n])
    for i in range(n):
        a, b = indptr[i], indptr[i + 1]
        for s in range(a, b):
            data[s] = 1.0 / count[i]
    return data, indices, indptr


def spatial_mean_from_index_pairs(pi: np.ndarray, pj: np.ndarray, n: int) -> sp.csr_matrix:
    """``spatial_mean_operator`` from unordered neighbour pairs given as index arrays (pi[k], pj[k]),
    i ≠ j, each pair once, built as CSR directly (a Numba pass: SciPy's COO conversion took most
    of a frame's 10.5 ms at paper scale, BENCHMARKS.md)."""
    data, indices, indptr = _row_normalised_csr(np.ascontiguousarray(pi, dtype=np.int64),
                                                np.ascontiguousarray(pj, dtype=np.int64), int(n))
    return sp.csr_matrix((data, indices, indptr), shape=(n, n))


def temporal_mean_operator(frames: int, w: int) -> sp.csr_matrix:
    """(frames, frames): row j averages frames k with 0 < |k − j| <= w_j, where the window
    w_j = min(w, j, frames − 1 − j) shrinks symmetrically near the ends, so a velocity that
    changes linearly in time (a constant acceleration, e.g. a free fall) is its own mean and costs
    nothing; the first and last frames have no temporal term (an empty row)."""
    rows, cols, vals = [], [], []
    for j in range(frames):
        wj = min(w, j, frames - 1 - j)
        ks = [k for k in range(j - wj, j + wj + 1) if k != j]
        if ks:
            rows += [j] * len(ks)
            cols += ks
            vals += [1.0 / len(ks)] * len(ks)
    return sp.csr_matrix((vals, (rows, cols)), shape=(frames, frames))


@dataclass
class SmoothnessTerm:
    """E_c of Eq. 4 for fixed neighbour sets.

    spatial: one (n, n) averaging operator per frame (``spatial_mean_operator``);
    w: temporal half-window in frames; c31 + c32 = 1.
    """

    spatial: list[sp.csr_matrix]
    w: int
    c31: float = 0.5
    c32: float = 0.5
    _temporal: sp.csr_matrix | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if abs(self.c31 + self.c32 - 1.0) > 1e-12 or self.c31 < 0 or self.c32 < 0:
            raise ValueError(f"E_c weights must be >= 0 and sum to 1, got c31={self.c31}, c32={self.c32}")
        if self.w < 1:
            raise ValueError(f"E_c temporal window w must be >= 1, got {self.w}")

    def __call__(self, V: np.ndarray) -> TermValue:
        F, n, _ = V.shape
        if len(self.spatial) != F:
            raise ValueError(f"E_c: {len(self.spatial)} spatial operators for {F} frames")
        if self._temporal is None or self._temporal.shape[0] != F:
            self._temporal = temporal_mean_operator(F, self.w)
        g = np.zeros_like(V)
        value = 0.0
        for j in range(F):  # spatial part: |D (I - A_j) v|^2, D masks particles without neighbours
            A = self.spatial[j]
            has = (A.getnnz(axis=1) > 0)[:, None]
            r = np.where(has, V[j] - A @ V[j], 0.0)
            value += self.c31 * float(np.sum(r * r))
            g[j] += 2 * self.c31 * (r - A.T @ r)
        T = self._temporal  # temporal part, per particle and axis: |D (I - T) v|^2 along frames
        flat = V.reshape(F, -1)
        r = np.where((T.getnnz(axis=1) > 0)[:, None], flat - T @ flat, 0.0)
        value += self.c32 * float(np.sum(r * r))
        g += (2 * self.c32 * (r - T.T @ r)).reshape(V.shape)
        return TermValue("E_c", value, np.zeros_like(V), g)

    def window_range(self, a: int, b: int) -> tuple[int, int]:
        """The frames ``lo .. hi - 1`` whose velocities the terms touching frames a..b read."""
        F = len(self.spatial)
        return max(0, a - 2 * self.w), min(F, b + 2 * self.w + 1)

    def local(self, Vs: np.ndarray, lo: int, a: int, b: int) -> tuple[float, np.ndarray]:
        """The part of E_c that depends on the velocities of frames a..b, and its gradient
        with respect to them.  ``Vs`` holds frames ``lo .. lo + len(Vs) - 1`` with
        ``(lo, lo + len(Vs)) == window_range(a, b)``.  The rest of E_c does not change when
        only frames a..b do, so differences of ``local`` are differences of E_c."""
        F = len(self.spatial)
        if self._temporal is None or self._temporal.shape[0] != F:
            self._temporal = temporal_mean_operator(F, self.w)
        hi = lo + len(Vs)
        if (lo, hi) != self.window_range(a, b):
            raise ValueError(f"E_c window: frames {lo}..{hi - 1} given, {self.window_range(a, b)} needed")
        g = np.zeros_like(Vs)
        value = 0.0
        for j in range(a, b + 1):
            A = self.spatial[j]
            has = (A.getnnz(axis=1) > 0)[:, None]
            r = np.where(has, Vs[j - lo] - A @ Vs[j - lo], 0.0)
            value += self.c31 * float(np.sum(r * r))
            g[j - lo] += 2 * self.c31 * (r - A.T @ r)
        r0, r1 = max(0, a - self.w), min(F - 1, b + self.w)
        Tr = self._temporal[r0:r1 + 1, lo:hi]
        flat = Vs.reshape(hi - lo, -1)
        has = (self._temporal[r0:r1 + 1].getnnz(axis=1) > 0)[:, None]
        r = np.where(has, flat[r0 - lo:r1 - lo + 1] - Tr @ flat, 0.0)
        value += self.c32 * float(np.sum(r * r))
        gt = -(Tr.T @ r)
        gt[r0 - lo:r1 - lo + 1] += r
        g += (2 * self.c32 * gt).reshape(Vs.shape)
        return value, g[a - lo:b - lo + 1]


@dataclass
class WeightedCost:
    """E = Σ c_k E_k over named terms (Eq. 2); ``evaluate`` reports every term on its own."""

    weights: dict[str, float]
    terms: Callable[[np.ndarray, np.ndarray], list[TermValue]]

    def evaluate(self, X: np.ndarray, V: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, dict[str, float]]:
        """Returns (E, dE/dX, dE/dV, {term name: unweighted value})."""
        total, gx, gv, parts = 0.0, np.zeros_like(X), np.zeros_like(V), {}
        for t in self.terms(X, V):
            c = self.weights.get(t.name, 0.0)
            parts[t.name] = t.value
            total += c * t.value
            gx += c * t.grad_x
            gv += c * t.grad_v
        return total, gx, gv, parts
