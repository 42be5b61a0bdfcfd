"""Grid description for the gas simulator: a box of cubic cells."""
from __future__ import annotations

import numpy as np

__all__ = ["GridSpec"]


class GridSpec:
    """An axis-aligned box split into ``res`` cubic cells.

    Parameters
    ----------
    res : three positive ints, the number of cells along x, y and z.
    lower, upper : three floats each, the box corners in metres.

    The cell size ``dx`` must be the same along all three axes (the MAC
    discretisation in this package assumes cubic cells); a box whose edges do
    not divide into cubes raises ``ValueError``.
    """

    __slots__ = ("res", "lower", "upper", "dx")

    def __init__(self, res, lower=(0.0, 0.0, 0.0), upper=(1.0, 1.0, 1.0)):
        res_t = tuple(res)
        if len(res_t) != 3:
            raise ValueError(f"grid size must have three entries, got res={res!r}")
        for r in res_t:
            if int(r) != r:
                raise ValueError(f"grid size must be integers, got res={res!r}")
        res_t = tuple(int(r) for r in res_t)
        if any(r <= 0 for r in res_t):
            raise ValueError(f"grid size must be positive along every axis, got res={res_t}")
        lo = tuple(float(a) for a in lower)
        hi = tuple(float(a) for a in upper)
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError("lower and upper must each have three coordinates")
        if not all(np.isfinite(lo + hi)):
            raise ValueError(f"box corners must be finite, got lower={lo}, upper={hi}")
        if any(h <= l for l, h in zip(lo, hi)):
            raise ValueError(f"upper must exceed lower on every axis, got lower={lo}, upper={hi}")
        sizes = [(h - l) / r for l, h, r in zip(lo, hi, res_t)]
        d0 = sizes[0]
        if any(abs(s - d0) > 1e-9 * d0 for s in sizes):
            raise ValueError(
                "cells must be cubic: cell sizes along x, y, z are "
                f"{sizes[0]:.6g}, {sizes[1]:.6g}, {sizes[2]:.6g} m "
                f"(res={res_t}, extent={tuple(h - l for l, h in zip(lo, hi))})"
            )
        self.res = res_t
        self.lower = lo
        self.upper = hi
        self.dx = float(d0)

    # -- geometry helpers -------------------------------------------------
    @property
    def shape(self):
        return self.res

    @property
    def cell_volume(self) -> float:
        return self.dx ** 3

    def cell_centres(self) -> np.ndarray:
        """(nx, ny, nz, 3) float64 coordinates of the cell centres, metres."""
        return self._points((0.5, 0.5, 0.5), self.res)

    def face_centres(self, axis: int) -> np.ndarray:
        """Centres of the faces normal to ``axis`` (0, 1, 2), shape of that MAC component + (3,)."""
        if axis not in (0, 1, 2):
            raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
        offs = [0.5, 0.5, 0.5]
        offs[axis] = 0.0
        shape = list(self.res)
        shape[axis] += 1
        return self._points(tuple(offs), tuple(shape))

    def _points(self, offs, shape):
        axes = [self.lower[a] + (np.arange(shape[a], dtype=np.float64) + offs[a]) * self.dx
                for a in range(3)]
        X, Y, Z = np.meshgrid(*axes, indexing="ij")
        return np.stack([X, Y, Z], axis=-1)

    def __repr__(self):
        return f"GridSpec(res={self.res}, lower={self.lower}, upper={self.upper})"

    def __eq__(self, other):
        return (isinstance(other, GridSpec) and self.res == other.res
                and self.lower == other.lower and self.upper == other.upper)

    def __hash__(self):
        return hash((self.res, self.lower, self.upper))
