"""Pressure projection on the MAC grid.

Conventions.  For a cell c let ``D_c`` be the sum of outgoing face velocities
(m/s), so the divergence is ``D_c / dx``.  With ``psi = p * dt / (rho * dx)``
the projection is ``u_f <- u_f - (psi_right - psi_left)`` on every open face,
and zero divergence requires ``A psi = -D`` where ``A`` is the graph Laplacian
of the open faces (``(A x)_c = sum over open faces of (x_c - x_neighbour)``).
Walls and solid faces are closed faces: no flux, and no pressure coupling,
which is the Neumann condition.

* Without obstacles ``A`` is the cell-centred Neumann Laplacian of a box;
  the DCT-II diagonalises it exactly, so one forward and one inverse
  transform solve it to rounding error.
* With obstacles the masked ``A`` is solved by conjugate gradients, using
  the obstacle-free DCT solve as the preconditioner.
"""
from __future__ import annotations

import math
import os

import numpy as np
import scipy.fft
from numba import njit, prange

__all__ = [
    "mac_divergence_sum", "DCTPoisson", "solve_neumann_dct", "apply_masked_laplacian",
    "pcg_solve", "subtract_gradient", "subtract_gradient_masked", "face_open_masks",
]

_JIT = dict(fastmath=False, cache=True)
# scipy.fft thread count for the DCT solve.  By default it is Numba's thread count at the
# time of the solve: the kernels' threads are idle while the transform runs, so the transform
# takes the same cores (a database worker that limits Numba to one thread gets one FFT
# thread).  The FEATHERFALL_FFT_WORKERS environment variable fixes the count instead.  (One
# thread was the default while the kernels' threads spun for long after each parallel loop,
# which took the second core from the transform; see BENCHMARKS.md, gas step.)
FFT_WORKERS = int(os.environ["FEATHERFALL_FFT_WORKERS"]) if os.environ.get("FEATHERFALL_FFT_WORKERS") else None


def fft_workers():
    """Threads for the DCT solve: FEATHERFALL_FFT_WORKERS if set, else Numba's thread count."""
    if FFT_WORKERS is not None:
        return max(1, FFT_WORKERS)
    import numba

    return max(1, numba.get_num_threads())


@njit(parallel=True, **_JIT)
def mac_divergence_sum(u, v, w, out):
    """out[c] = sum of outgoing face velocities of cell c (m/s)."""
    nx, ny, nz = out.shape
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                out[i, j, k] = (u[i + 1, j, k] - u[i, j, k] + v[i, j + 1, k] - v[i, j, k]
                                + w[i, j, k + 1] - w[i, j, k])


@njit(parallel=True, **_JIT)
def _divide_by_eigen(a, inv_mu):
    n0, n1, n2 = a.shape
    for i in prange(n0):
        for j in range(n1):
            for k in range(n2):
                a[i, j, k] *= inv_mu[i, j, k]


class DCTPoisson:
    """Exact solver of ``A x = b`` for the Neumann box Laplacian ``A`` (index units).

    The constant null space is removed: the returned ``x`` has zero mean, and
    the mean of ``b`` is ignored (it is zero for any closed-box divergence).
    """

    def __init__(self, res, workers=None):
        self.res = tuple(int(r) for r in res)
        self.workers = None if workers is None else int(workers)
        mus = [4.0 * np.sin(np.pi * np.arange(n) / (2.0 * n)) ** 2 for n in self.res]
        mu = mus[0][:, None, None] + mus[1][None, :, None] + mus[2][None, None, :]
        with np.errstate(divide="ignore"):
            inv = 1.0 / mu
        inv[0, 0, 0] = 0.0
        self.inv_mu = np.ascontiguousarray(inv)

    def solve(self, b, overwrite_b=False):
        """The zero-mean solution; ``overwrite_b`` lets the transform reuse ``b``'s memory."""
        workers = fft_workers() if self.workers is None else self.workers
        hat = scipy.fft.dctn(b, type=2, norm="ortho", workers=workers, overwrite_x=overwrite_b)
        _divide_by_eigen(hat, self.inv_mu)
        return scipy.fft.idctn(hat, type=2, norm="ortho", workers=workers, overwrite_x=True)


def solve_neumann_dct(b):
    """Convenience wrapper: zero-mean solution of the Neumann box Laplacian system ``A x = b``."""
    return DCTPoisson(b.shape).solve(np.asarray(b, dtype=np.float64))


@njit(parallel=True, **_JIT)
def subtract_gradient(u, v, w, psi, uo, vo, wo, sign=1.0):
    """uo = u - sign * grad psi on interior faces; wall faces of the normal component are zero.

    ``sign = -1`` takes the solve of ``+D`` (which is ``-psi``) without negating it first."""
    nx, ny, nz = psi.shape
    for i in prange(nx + 1):
        for j in range(ny):
            for k in range(nz):
                if i == 0 or i == nx:
                    uo[i, j, k] = 0.0
                else:
                    uo[i, j, k] = u[i, j, k] - sign * (psi[i, j, k] - psi[i - 1, j, k])
    for i in prange(nx):
        for j in range(ny + 1):
            for k in range(nz):
                if j == 0 or j == ny:
                    vo[i, j, k] = 0.0
                else:
                    vo[i, j, k] = v[i, j, k] - sign * (psi[i, j, k] - psi[i, j - 1, k])
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz + 1):
                if k == 0 or k == nz:
                    wo[i, j, k] = 0.0
                else:
                    wo[i, j, k] = w[i, j, k] - sign * (psi[i, j, k] - psi[i, j, k - 1])


@njit(parallel=True, **_JIT)
def subtract_gradient_masked(u, v, w, psi, ou, ov, ow, uo, vo, wo):
    """Like :func:`subtract_gradient`, but closed faces (open mask 0) are set to zero."""
    nx, ny, nz = psi.shape
    for i in prange(nx + 1):
        for j in range(ny):
            for k in range(nz):
                if ou[i, j, k]:
                    uo[i, j, k] = u[i, j, k] - (psi[i, j, k] - psi[i - 1, j, k])
                else:
                    uo[i, j, k] = 0.0
    for i in prange(nx):
        for j in range(ny + 1):
            for k in range(nz):
                if ov[i, j, k]:
                    vo[i, j, k] = v[i, j, k] - (psi[i, j, k] - psi[i, j - 1, k])
                else:
                    vo[i, j, k] = 0.0
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz + 1):
                if ow[i, j, k]:
                    wo[i, j, k] = w[i, j, k] - (psi[i, j, k] - psi[i, j, k - 1])
                else:
                    wo[i, j, k] = 0.0


def face_open_masks(solid):
    """Boolean masks of faces that carry flow: interior faces between two fluid cells."""
    fluid = ~np.asarray(solid, dtype=bool)
    nx, ny, nz = fluid.shape
    ou = np.zeros((nx + 1, ny, nz), dtype=np.bool_)
    ov = np.zeros((nx, ny + 1, nz), dtype=np.bool_)
    ow = np.zeros((nx, ny, nz + 1), dtype=np.bool_)
    ou[1:nx] = fluid[1:] & fluid[:-1]
    ov[:, 1:ny] = fluid[:, 1:] & fluid[:, :-1]
    ow[:, :, 1:nz] = fluid[:, :, 1:] & fluid[:, :, :-1]
    return ou, ov, ow


@njit(parallel=True, **_JIT)
def apply_masked_laplacian(x, ou, ov, ow, out):
    """out = A x for the graph Laplacian of the open faces (zero on cells with no open face)."""
    nx, ny, nz = x.shape
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                c = x[i, j, k]
                s = 0.0
                if ou[i, j, k]:
                    s += c - x[i - 1, j, k]
                if ou[i + 1, j, k]:
                    s += c - x[i + 1, j, k]
                if ov[i, j, k]:
                    s += c - x[i, j - 1, k]
                if ov[i, j + 1, k]:
                    s += c - x[i, j + 1, k]
                if ow[i, j, k]:
                    s += c - x[i, j, k - 1]
                if ow[i, j, k + 1]:
                    s += c - x[i, j, k + 1]
                out[i, j, k] = s


@njit(parallel=True, **_JIT)
def _mask_and_demean(z, fluid, n_fluid):
    # zero solid cells, then remove the fluid mean (keeps iterates away from the null space)
    nx, ny, nz = z.shape
    part = np.zeros(nx)
    for i in prange(nx):
        s = 0.0
        for j in range(ny):
            for k in range(nz):
                if fluid[i, j, k]:
                    s += z[i, j, k]
        part[i] = s
    m = part.sum() / n_fluid
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                if fluid[i, j, k]:
                    z[i, j, k] -= m
                else:
                    z[i, j, k] = 0.0


@njit(parallel=True, **_JIT)
def _dot(a, b):
    n0 = a.shape[0]
    part = np.zeros(n0)
    for i in prange(n0):
        s = 0.0
        for j in range(a.shape[1]):
            for k in range(a.shape[2]):
                s += a[i, j, k] * b[i, j, k]
        part[i] = s
    return part.sum()


@njit(parallel=True, **_JIT)
def _axpy2(x, p, r, ap, alpha):
    # x += alpha p ; r -= alpha Ap
    n0, n1, n2 = x.shape
    for i in prange(n0):
        for j in range(n1):
            for k in range(n2):
                x[i, j, k] += alpha * p[i, j, k]
                r[i, j, k] -= alpha * ap[i, j, k]


@njit(parallel=True, **_JIT)
def _xpby(z, p, beta):
    # p = z + beta p
    n0, n1, n2 = p.shape
    for i in prange(n0):
        for j in range(n1):
            for k in range(n2):
                p[i, j, k] = z[i, j, k] + beta * p[i, j, k]


def pcg_solve(b, ou, ov, ow, fluid, precond, x0=None, tol=1e-6, max_iter=1000):
    """Preconditioned CG for ``A x = b`` on the fluid cells.

    ``precond`` is a :class:`DCTPoisson` of the same box.  Stops when
    ``||b - A x|| <= tol * ||b||`` (2-norms over fluid cells).  Returns
    ``(x, iterations, relative_residual)``.
    """
    n_fluid = int(fluid.sum())
    x = np.zeros_like(b) if x0 is None else x0.copy()
    ap = np.empty_like(b)
    apply_masked_laplacian(x, ou, ov, ow, ap)
    r = b - ap
    r[~fluid] = 0.0
    bnorm = math.sqrt(_dot(b, b))
    if bnorm == 0.0:
        x[:] = 0.0
        return x, 0, 0.0
    rnorm = math.sqrt(_dot(r, r))
    if rnorm <= tol * bnorm:
        return x, 0, rnorm / bnorm
    z = precond.solve(r)
    _mask_and_demean(z, fluid, n_fluid)
    p = z.copy()
    rz = _dot(r, z)
    it = 0
    while it < max_iter:
        it += 1
        apply_masked_laplacian(p, ou, ov, ow, ap)
        pap = _dot(p, ap)
        if pap <= 0.0:
            break
        alpha = rz / pap
        _axpy2(x, p, r, ap, alpha)
        rnorm = math.sqrt(_dot(r, r))
        if rnorm <= tol * bnorm:
            break
        z = precond.solve(r)
        _mask_and_demean(z, fluid, n_fluid)
        rz_new = _dot(r, z)
        beta = rz_new / rz
        rz = rz_new
        _xpby(z, p, beta)
    return x, it, rnorm / bnorm
