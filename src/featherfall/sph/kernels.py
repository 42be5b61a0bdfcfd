"""Smoothing kernel of the SPH model (paper Appendix B, the kernel ``w(r, h)``).

Choice: the Wendland C2 kernel in 3D with compact support radius ``2 h``::

    W(r, h) = 21 / (16 pi h^3) * (1 - q/2)^4 * (2 q + 1),   q = r / h <= 2

Reasons for Wendland C2 rather than the cubic spline:

* it has no pairing (clumping) instability, which matters because the gas
  starts on a regular lattice and is only weakly compressible;
* its gradient ``grad W = -105 / (16 pi h^5) (1 - q/2)^3 dx`` has no ``1/r``
  factor, so it is smooth at ``r = 0`` (useful for the later derivatives of
  the spacetime residuals through the predictor, paper section 5);
* it is positive everywhere inside its support, so densities stay positive.

Lengths are metres; ``W`` has units 1/m^3 and ``grad W`` 1/m^4.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Support radius in units of the smoothing length h.
SUPPORT = 2.0

_C0 = 21.0 / (16.0 * math.pi)  # normalisation of W times h^3
_C1 = 105.0 / (16.0 * math.pi)  # normalisation of grad W times h^5


@njit(cache=True, inline="always")
def w_scalar(r, h):
    """Kernel value for one distance ``r`` (m) and smoothing length ``h`` (m); 1/m^3."""
    q = r / h
    if q >= 2.0:
        return 0.0
    t = 1.0 - 0.5 * q
    return _C0 / (h * h * h) * t * t * t * t * (2.0 * q + 1.0)


@njit(cache=True, inline="always")
def grad_factor(r, h):
    """Scalar ``g`` with ``grad_i W(|x_i - x_j|, h) = g * (x_i - x_j)``; units 1/m^5.

    ``g = (dW/dr) / r = -105 / (16 pi h^5) (1 - q/2)^3``; finite at ``r = 0``.
    """
    q = r / h
    if q >= 2.0:
        return 0.0
    t = 1.0 - 0.5 * q
    h2 = h * h
    return -_C1 / (h2 * h2 * h) * t * t * t


def _check_h(h) -> float:
    h = float(h)
    if not np.isfinite(h) or h <= 0.0:
        raise ValueError(f"smoothing length h must be a finite positive number of metres, got {h!r}")
    return h


def kernel(r, h):
    """Wendland C2 kernel ``w(r, h)`` of Appendix B, normalised so that ∫ W dV = 1 in 3D.

    Parameters
    ----------
    r : (n,) float array, metres; distances ``|x_i - x_j|`` (must be >= 0).
    h : float, metres; smoothing length (support radius is ``2 h``).

    Returns
    -------
    (n,) float64, 1/m^3.
    """
    h = _check_h(h)
    r = np.asarray(r, dtype=np.float64)
    if np.any(r < 0) or not np.all(np.isfinite(r)):
        raise ValueError("kernel: distances r must be finite and non-negative")
    q = r / h
    t = np.clip(1.0 - 0.5 * q, 0.0, None)
    return _C0 / h**3 * t**4 * (2.0 * q + 1.0)


def kernel_grad(dx, h):
    """Gradient ``∇_i w(|x_i - x_j|, h)`` with respect to ``x_i`` (used in Eq. 9).

    Parameters
    ----------
    dx : (n, 3) float array, metres; offsets ``x_i - x_j``.
    h : float, metres; smoothing length.

    Returns
    -------
    (n, 3) float64, 1/m^4. It points from ``x_i`` towards ``x_j`` (the kernel
    decreases with distance), and is antisymmetric in ``dx``.
    """
    h = _check_h(h)
    dx = np.asarray(dx, dtype=np.float64)
    if dx.ndim != 2 or dx.shape[1] != 3:
        raise ValueError(f"kernel_grad: dx must have shape (n, 3), got {dx.shape}")
    r = np.sqrt(np.einsum("ij,ij->i", dx, dx))
    t = np.clip(1.0 - 0.5 * r / h, 0.0, None)
    return (-_C1 / h**5 * t**3)[:, None] * dx
