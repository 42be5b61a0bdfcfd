"""Two small curve tools the planner and the measures use on every run, in NumPy.

* :func:`gaussian_smooth` -- a Gaussian low-pass along one axis, the ends held (the values
  beyond an end repeat it), the kernel cut at four standard deviations.
* :func:`spline_resample` -- the cubic spline through points at integer knots 0 .. p-1, with
  not-a-knot ends, evaluated anywhere in [0, p-1].

SciPy has both (``ndimage.gaussian_filter1d`` with ``mode="nearest"``, ``interpolate.CubicSpline``)
and the tests compare with them; they are written here because importing those SciPy modules
took a third of a second of every ``featherfall plan`` (docs/design.md, "Written by hand").
"""
from __future__ import annotations

import numpy as np

__all__ = ["gaussian_smooth", "spline_resample"]

TRUNCATE = 4.0  # the kernel's half-width in standard deviations


def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalised Gaussian weights on offsets -r .. r, r = int(TRUNCATE * sigma + 0.5)."""
    r = int(TRUNCATE * float(sigma) + 0.5)
    x = np.arange(-r, r + 1, dtype=float)
    w = np.exp(-0.5 * (x / float(sigma)) ** 2)
    return w / w.sum()


def gaussian_smooth(x: np.ndarray, sigma: float, axis: int = 0) -> np.ndarray:
    """Gaussian low-pass of ``x`` along ``axis`` (sigma in samples), ends held; sigma <= 0
    returns a copy."""
    x = np.asarray(x, float)
    if sigma <= 0 or x.shape[axis] == 0:
        return x.copy()
    w = gaussian_kernel(sigma)
    r = (len(w) - 1) // 2
    y = np.moveaxis(x, axis, 0)
    n = y.shape[0]
    pad = np.concatenate([np.repeat(y[:1], r, 0), y, np.repeat(y[-1:], r, 0)])
    out = np.zeros_like(y)
    for j, wj in enumerate(w):
        out += wj * pad[j:j + n]
    return np.moveaxis(out, 0, axis)


def _second_derivatives(y: np.ndarray) -> np.ndarray:
    """Second derivatives at the knots of the not-a-knot cubic spline through y (p, d), p >= 4,
    unit knot spacing.  The not-a-knot rows (M0 - 2 M1 + M2 = 0 and its mirror) folded into the
    first and last interior rows give M1 = d1 and M(p-2) = d(p-2) exactly; the rows between are
    tridiagonal, M(i-1) + 4 Mi + M(i+1) = 6 di, solved by elimination (Thomas)."""
    p = len(y)
    d = np.zeros_like(y)
    d[1:-1] = y[2:] - 2.0 * y[1:-1] + y[:-2]
    M = np.zeros_like(y)
    M[1] = d[1]
    M[p - 2] = d[p - 2]
    m = p - 4  # unknowns M2 .. M(p-3)
    if m > 0:
        rhs = 6.0 * d[2:p - 2].copy()
        rhs[0] -= M[1]
        rhs[-1] -= M[p - 2]
        diag = np.full(m, 4.0)
        for i in range(1, m):  # forward sweep; the off-diagonals are 1
            f = 1.0 / diag[i - 1]
            diag[i] -= f
            rhs[i] -= f * rhs[i - 1]
        sol = np.empty_like(rhs)
        sol[-1] = rhs[-1] / diag[-1]
        for i in range(m - 2, -1, -1):
            sol[i] = (rhs[i] - sol[i + 1]) / diag[i]
        M[2:p - 2] = sol
    M[0] = 2.0 * M[1] - M[2]
    M[p - 1] = 2.0 * M[p - 2] - M[p - 3]
    return M


def spline_resample(y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The not-a-knot cubic spline through y (p, ...) at knots 0 .. p-1, at positions u (m,).

    Two points give the straight line and three the parabola through them (as not-a-knot
    means for so few points); u outside [0, p-1] continues the end pieces."""
    y = np.asarray(y, float)
    u = np.asarray(u, float)
    p = len(y)
    flat = y.reshape(p, -1)
    if p == 1:
        out = np.repeat(flat, len(u), 0)
    elif p == 2:
        out = flat[0] + u[:, None] * (flat[1] - flat[0])
    elif p == 3:
        a = flat[0]
        b = -1.5 * flat[0] + 2.0 * flat[1] - 0.5 * flat[2]
        c = 0.5 * (flat[0] - 2.0 * flat[1] + flat[2])
        uu = u[:, None]
        out = a + uu * (b + uu * c)
    else:
        M = _second_derivatives(flat)
        i = np.clip(np.floor(u).astype(np.int64), 0, p - 2)
        t = (u - i)[:, None]
        s = 1.0 - t
        out = (s * flat[i] + t * flat[i + 1]
               + ((s ** 3 - s) * M[i] + (t ** 3 - t) * M[i + 1]) / 6.0)
    return out.reshape((len(u),) + y.shape[1:])
