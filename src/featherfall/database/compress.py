"""Canonical framing and SVD compression of one group's segments (§3.2).

§3.2 compresses each length group with a singular value decomposition, as in
James and Fatahalian (2003): the SVD reduces the dimension that represents a
segment, not the number of segments.  Before the SVD every segment is put in
a canonical frame (:func:`canonicalize`) so that the basis spends its rank on
shape rather than on where a segment sits or which way it heads; the planner
(§4) re-places segments by a rigid transform anyway.

Layout: a group of ``n`` segments of ``L`` frames is ``X`` of shape
``(n, L, 3)`` metres; flattened rows are ``X.reshape(n, 3 L)`` in point-major
order ``[x0, y0, z0, x1, y1, z1, ...]``.
"""

from __future__ import annotations

import numpy as np

#: Horizontal chords shorter than this (metres) are treated as zero: no rotation.
MIN_CHORD_M = 1e-12


def _horizontal_axes(vertical_axis: int) -> tuple[int, int]:
    if vertical_axis not in (0, 1, 2):
        raise ValueError(f"vertical_axis must be 0, 1 or 2, got {vertical_axis}")
    h = [a for a in (0, 1, 2) if a != vertical_axis]
    return h[0], h[1]


def canonicalize(
    segment: np.ndarray, *, vertical_axis: int = 1, rotate: bool = True
) -> tuple[np.ndarray, np.ndarray, float]:
    """Put one segment in its canonical frame (§3.2, before the SVD).

    Parameters
    ----------
    segment : (L, 3) positions, metres.
    vertical_axis : index of the up axis (default 1, Y).
    rotate : if False only translate (``R`` is the identity, yaw 0).

    Returns
    -------
    canonical : (L, 3) metres, ``canonical[j] = R @ (segment[j] - segment[0])``.
    R : (3, 3) proper rotation about the vertical axis only.
    yaw : float, radians: heading of the chord's horizontal part, measured
        from the first horizontal axis toward the second (for Y up: from +X
        toward +Z, ``atan2(dz, dx)``); ``R`` undoes it.

    The first point goes to the origin; the rotation turns the horizontal
    part of the chord ``segment[-1] - segment[0]`` onto the first horizontal
    axis (+X for Y up).  Because ``R`` only turns about the vertical axis the
    vertical coordinates are unchanged relative to the start, so gravity keeps
    pointing down in every canonical segment.  A horizontal chord shorter than
    :data:`MIN_CHORD_M` (e.g. a purely vertical fall) gets no rotation.
    To map back: ``segment = canonical @ R + segment[0]`` (see :func:`uncanonicalize`).
    """
    p = np.asarray(segment, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"canonicalize: segment must be (L, 3) with L >= 1, got {p.shape}")
    h1, h2 = _horizontal_axes(vertical_axis)
    rel = p - p[0]
    R = np.eye(3)
    yaw = 0.0
    if rotate:
        chord = rel[-1]
        hlen = float(np.hypot(chord[h1], chord[h2]))
        if hlen >= MIN_CHORD_M:
            c, s = chord[h1] / hlen, chord[h2] / hlen
            R[h1, h1], R[h1, h2] = c, s
            R[h2, h1], R[h2, h2] = -s, c
            yaw = float(np.arctan2(chord[h2], chord[h1]))
    return rel @ R.T, R, yaw


def uncanonicalize(canonical: np.ndarray, R: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of :func:`canonicalize`: ``(L, 3)`` canonical -> ``(L, 3)`` metres
    placed with rotation ``R`` (3, 3) and start point ``origin`` (3,)."""
    return np.asarray(canonical, float) @ np.asarray(R, float) + np.asarray(origin, float)


class SegmentBasis:
    """SVD compression of one length group's canonical segments (§3.2).

    Parameters
    ----------
    energy : float in (0, 1], default 0.999. Share of the squared Frobenius
        norm of the *centred* data matrix to keep: the rank is the smallest
        ``r`` with ``sum(s[:r]**2) / sum(s**2) >= energy`` (``s`` the singular
        values).
    max_rank : optional cap on the rank; when it binds, ``energy_kept_`` may be
        below ``energy``.

    Learned attributes (after :meth:`fit` on ``X`` of shape ``(n, L, 3)``)
    ----------------------------------------------------------------------
    length_ : int, L (frames per segment).
    mean_ : (3 L,) mean flattened segment, metres.
    basis_ : (rank, 3 L) orthonormal rows (right singular vectors).
    singular_values_ : (min(n, 3 L),) all singular values of the centred data.
    coeffs_ : (n, rank) coefficients of the training segments, metres.
    rank_ : int.
    energy_kept_ : float, kept share of the centred squared norm (1.0 when
        the centred data is zero).
    reconstruction_error_m_ : {"rms": float, "max": float}, the Euclidean
        distance between each original and reconstructed point, metres, over
        all points of all training segments.

    Degenerate case: with one segment (or all segments identical) the centred
    data is zero, so the rank is 0, the mean alone reproduces the data exactly
    and coefficients have shape ``(n, 0)``.
    """

    def __init__(self, energy: float = 0.999, max_rank: int | None = None):
        if not 0.0 < energy <= 1.0:
            raise ValueError(f"SegmentBasis: energy must be in (0, 1], got {energy}")
        if max_rank is not None and max_rank < 0:
            raise ValueError(f"SegmentBasis: max_rank must be >= 0, got {max_rank}")
        self.energy = float(energy)
        self.max_rank = max_rank

    # -- fitting ---------------------------------------------------------
    def fit(self, X: np.ndarray) -> "SegmentBasis":
        """Fit on ``X`` (n, L, 3) canonical segments, metres."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 3 or X.shape[2] != 3 or X.shape[0] < 1:
            raise ValueError(f"SegmentBasis.fit: X must be (n, L, 3) with n >= 1, got {X.shape}")
        n, L, _ = X.shape
        D = X.reshape(n, 3 * L)
        self.length_ = int(L)
        self.mean_ = D.mean(axis=0)
        C = D - self.mean_
        _, s, vt = np.linalg.svd(C, full_matrices=False)
        self.singular_values_ = s
        sq = s**2
        total = float(sq.sum())
        # relative tolerance on the total so float round-off cannot invent rank
        if total <= 1e-24 * max(1.0, float((D**2).sum())):
            rank, kept = 0, 1.0
        else:
            cum = np.cumsum(sq) / total
            rank = int(np.searchsorted(cum, self.energy - 1e-12) + 1)
            rank = min(rank, s.size)
            if self.max_rank is not None:
                rank = min(rank, int(self.max_rank))
            kept = float(cum[rank - 1]) if rank > 0 else 0.0
        self.rank_ = rank
        self.energy_kept_ = kept
        self.basis_ = np.ascontiguousarray(vt[:rank])
        self.coeffs_ = C @ self.basis_.T
        self.reconstruction_error_m_ = self._errors(X, self.inverse_transform(self.coeffs_))
        return self

    @staticmethod
    def _errors(X: np.ndarray, Y: np.ndarray) -> dict[str, float]:
        d = np.linalg.norm(X - Y, axis=2)
        return {"rms": float(np.sqrt(np.mean(d**2))), "max": float(d.max())}

    # -- projection ------------------------------------------------------
    def transform(self, X: np.ndarray) -> np.ndarray:
        """``(n, L, 3)`` -> ``(n, rank)`` coefficients (a single ``(L, 3)`` -> ``(rank,)``)."""
        X = np.asarray(X, dtype=float)
        single = X.ndim == 2
        if single:
            X = X[None]
        if X.shape[1:] != (self.length_, 3):
            raise ValueError(f"transform: expected (n, {self.length_}, 3), got {X.shape}")
        c = (X.reshape(X.shape[0], -1) - self.mean_) @ self.basis_.T
        return c[0] if single else c

    def inverse_transform(self, coeffs: np.ndarray) -> np.ndarray:
        """``(n, rank)`` -> ``(n, L, 3)`` metres (a single ``(rank,)`` -> ``(L, 3)``)."""
        c = np.asarray(coeffs, dtype=float)
        single = c.ndim == 1
        if single:
            c = c[None]
        if c.shape[1] != self.rank_:
            raise ValueError(f"inverse_transform: expected (n, {self.rank_}) coefficients, got {c.shape}")
        D = self.mean_ + c @ self.basis_
        out = D.reshape(c.shape[0], self.length_, 3)
        return out[0] if single else out

    def reconstruction_error(self, X: np.ndarray) -> dict[str, float]:
        """Pointwise Euclidean error (metres) ``{"rms", "max"}`` of projecting ``X`` (n, L, 3)."""
        X = np.asarray(X, dtype=float)
        return self._errors(X, self.inverse_transform(self.transform(X)))

    # -- storage ---------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (no pickles) for an NPZ; inverse of :meth:`from_arrays`."""
        return {
            "energy": np.asarray(self.energy),
            "max_rank": np.asarray(-1 if self.max_rank is None else self.max_rank),
            "length": np.asarray(self.length_),
            "mean": self.mean_,
            "basis": self.basis_.reshape(self.rank_, 3 * self.length_),
            "singular_values": self.singular_values_,
            "coeffs": self.coeffs_.reshape(-1, self.rank_),
            "energy_kept": np.asarray(self.energy_kept_),
            "error_rms_m": np.asarray(self.reconstruction_error_m_["rms"]),
            "error_max_m": np.asarray(self.reconstruction_error_m_["max"]),
        }

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "SegmentBasis":
        max_rank = int(d["max_rank"])
        obj = cls(energy=float(d["energy"]), max_rank=None if max_rank < 0 else max_rank)
        obj.length_ = int(d["length"])
        obj.mean_ = np.asarray(d["mean"], float)
        obj.basis_ = np.asarray(d["basis"], float)
        obj.rank_ = int(obj.basis_.shape[0])
        obj.singular_values_ = np.asarray(d["singular_values"], float)
        obj.coeffs_ = np.asarray(d["coeffs"], float).reshape(-1, obj.rank_)
        obj.energy_kept_ = float(d["energy_kept"])
        obj.reconstruction_error_m_ = {"rms": float(d["error_rms_m"]), "max": float(d["error_max_m"])}
        return obj
