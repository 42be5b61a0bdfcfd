"""Time stepping of the SPH predictor (paper section 5: from frame j-1 predict
``x~^j, v~^j``; Appendix B: Eq. 9-12).

Integrator: symplectic (semi-implicit) Euler, kick then drift::

    v' = v + dt a(x, v)
    x' = x + dt (v' + dv_xsph(x, v'))          (Eq. 10-11)

It is first order, explicit, needs one force evaluation per substep and maps
(x, v) at one substep to the next as a plain function, which keeps the later
derivative of the spacetime residuals simple.

Object drag (``SPHParams.drag``, off by default): ``a`` also holds, for each
object particle, the quadratic drag ``k_d |w| w`` of its slip ``w`` against
the Shepard-interpolated velocity of its gas neighbours, and on those gas
neighbours the opposite reaction (:mod:`featherfall.sph.forces`). It enters
the kick like every other acceleration, so the rigid averaging below turns
the per-particle drags into the cluster's mass-weighted mean drag.

Rigid objects: translation only. After the kick, every particle of object k
gets the mass-weighted mean velocity of its cluster (this conserves the
cluster's momentum exactly), and the drift moves all of them by the same
mass-weighted mean displacement, so the cluster's shape is kept exactly.
The paper (section 6) only uses the translation of each object's centre of
mass from the SPH stage and estimates rotation afterwards from drag.

Walls (when ``p.box`` is set): mirror ("ghost") particles. Before each force
evaluation every particle within the support ``2 h`` of a wall is reflected
across it (and across pairs and triples of walls near edges and corners),
with the normal velocity component negated (free slip). Ghosts carry the
source's mass, kind and density; they contribute to density, pressure,
viscosity, drag and XSPH of real particles, and are then dropped (a ghost
gas particle's share of an object's drag reaction is discarded with it; a
ghost object particle near a wall drags the real gas around it like its
source does, the mirror image of the object's wake, which cancels the normal
flow its source pushes into the wall). A gas lattice
offset by half a spacing from the walls is continued exactly by its mirror
images, so a gas at rest in the box stays at rest. After the drift, a gas
particle that crossed a wall is reflected back with its normal velocity
negated; an object cluster that crossed a wall is shifted back as a whole
and loses its outward velocity component (objects land on the floor).
"""

from __future__ import annotations

import itertools

import numpy as np

from .forces import accelerations, density, xsph_correction
from .model import SPHParams, validate_state
from .neighbours import neighbour_pairs

_COMBOS = [c for c in itertools.product((-1, 0, 1), repeat=3) if any(c)]


def mirror_ghosts(x, box, reach):
    """Mirror images of particles near the walls of ``box``.

    Parameters
    ----------
    x : (n, 3) m; box : (lower, upper) m; reach : m, image particles within
        this distance of a wall.

    Returns
    -------
    xg : (g, 3) m, image positions; src : (g,) int64 source index;
    flip : (g, 3) float64 in {-1, +1}, sign applied to the source velocity.
    """
    lo = np.asarray(box[0], dtype=np.float64)
    hi = np.asarray(box[1], dtype=np.float64)
    near_lo = (x - lo) < reach
    near_hi = (hi - x) < reach
    xs, srcs, flips = [], [], []
    for combo in _COMBOS:
        mask = np.ones(x.shape[0], dtype=bool)
        for a, s in enumerate(combo):
            if s == -1:
                mask &= near_lo[:, a]
            elif s == 1:
                mask &= near_hi[:, a]
        idx = np.nonzero(mask)[0]
        if idx.size == 0:
            continue
        xg = x[idx].copy()
        fl = np.ones((idx.size, 3))
        for a, s in enumerate(combo):
            if s == -1:
                xg[:, a] = 2.0 * lo[a] - xg[:, a]
                fl[:, a] = -1.0
            elif s == 1:
                xg[:, a] = 2.0 * hi[a] - xg[:, a]
                fl[:, a] = -1.0
        xs.append(xg)
        srcs.append(idx)
        flips.append(fl)
    if not xs:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty((0, 3))
    return np.concatenate(xs), np.concatenate(srcs), np.concatenate(flips)


def _rigid_mean(val, m, kind):
    """Replace rows of object particles by their cluster's mass-weighted mean."""
    obj = kind > 0
    if not obj.any():
        return val
    k = kind.astype(np.int64)
    mass = np.bincount(k, weights=m)
    out = val.copy()
    means = np.empty((mass.size, 3))
    for c in range(3):
        means[:, c] = np.bincount(k, weights=m * val[:, c]) / np.where(mass > 0, mass, 1.0)
    out[obj] = means[k[obj]]
    return out


def _walls(x, v, kind, box):
    lo = np.asarray(box[0])
    hi = np.asarray(box[1])
    gas = kind == 0
    for a in range(3):
        below = gas & (x[:, a] < lo[a])
        x[below, a] = 2 * lo[a] - x[below, a]
        v[below, a] = np.abs(v[below, a])
        above = gas & (x[:, a] > hi[a])
        x[above, a] = 2 * hi[a] - x[above, a]
        v[above, a] = -np.abs(v[above, a])
    xg = np.clip(x[gas], lo, hi)
    x[gas] = xg
    for k in np.unique(kind[kind > 0]):
        sel = kind == k
        cmin = x[sel].min(axis=0)
        cmax = x[sel].max(axis=0)
        shift = np.maximum(lo - cmin, 0.0) - np.maximum(cmax - hi, 0.0)
        if np.any(shift != 0):
            x[sel] += shift
            vel = v[sel]
            outward = ((shift > 0) & (vel[:, :] < 0)) | ((shift < 0) & (vel > 0))
            vel[outward] = 0.0
            v[sel] = vel
    return x, v


def _backend_numba():
    return neighbour_pairs, density, accelerations, xsph_correction


def substep(x, v, m, kind, p: SPHParams, dt, external=None, backend=None):
    """One substep without input checks; see :func:`step`. ``backend`` is a tuple
    ``(pairs_fn, density_fn, accelerations_fn, xsph_fn)`` with the signatures of
    this package's functions (the NumPy reference supplies its own)."""
    pairs_fn, dens_fn, acc_fn, xsph_fn = backend or _backend_numba()
    n = x.shape[0]
    if p.box is not None:
        xg, src, flip = mirror_ghosts(x, p.box, p.support)
        X = np.concatenate([x, xg])
        V = np.concatenate([v, v[src] * flip])
        M = np.concatenate([m, m[src]])
        K = np.concatenate([kind, kind[src]])
    else:
        src = flip = None
        X, V, M, K = x, v, m, kind
    # ghosts are stored after the real particles, so asking only for pairs with
    # i < n drops ghost-ghost pairs, which no real particle needs
    pairs = pairs_fn(X, p.support, n_query=n)
    rho = dens_fn(X, M, pairs, p.h, kind=K)
    if src is not None and src.size:
        rho[n:] = rho[src]
    ext = None
    if external is not None:
        ext = np.zeros((X.shape[0], 3))
        ext[:n] = external
    a = acc_fn(X, V, M, rho, pairs, p, external=ext, kind=K)[:n]
    v1 = _rigid_mean(v + dt * a, m, kind)
    V1 = v1 if src is None else np.concatenate([v1, v1[src] * flip])
    dv = xsph_fn(X, V1, M, rho, pairs, p, kind=K)[:n]
    u = _rigid_mean(v1 + dv, m, kind)
    x1 = x + dt * u
    if p.box is not None:
        x1, v1 = _walls(x1, v1, kind, p.box)
    return x1, v1


def _check(x, v, m, kind, external):
    x, v, m, kind = validate_state(x, v, m, kind)
    if external is not None:
        external = np.ascontiguousarray(external, dtype=np.float64)
        if external.shape != x.shape:
            raise ValueError(f"external accelerations must have shape {x.shape}, got {external.shape}")
        if not np.all(np.isfinite(external)):
            raise ValueError("external accelerations must be finite")
    return x, v, m, kind, external


def step(x, v, m, kind, p: SPHParams, dt, external=None, backend=None):
    """Advance all particles by one substep ``dt`` (s).

    Symplectic Euler with the Eq. 9 accelerations, XSPH drift (Eq. 10-11),
    translation-only rigid projection of object clusters, and mirror walls
    when ``p.box`` is set (see the module docstring).

    Parameters
    ----------
    x (n,3) m; v (n,3) m/s; m (n,) kg; kind (n,) int8 (0 gas, k>=1 object k-1);
    p : SPHParams; dt : s, > 0; external : (n,3) m/s^2 or None, held fixed
    over the substep.

    Returns
    -------
    x1 (n,3) m, v1 (n,3) m/s (new arrays).
    """
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a finite positive time in seconds, got {dt!r}")
    x, v, m, kind, external = _check(x, v, m, kind, external)
    return substep(x, v, m, kind, p, dt, external, backend)


def frame_step(x, v, m, kind, p: SPHParams, external=None, backend=None):
    """The predictor of section 5: ``p.substeps`` substeps of ``p.dt_frame / p.substeps``
    from frame j-1 give ``x~^j, v~^j``. Shapes and units as in :func:`step`;
    ``external`` (n,3) m/s^2 is held fixed over the frame."""
    x, v, m, kind, external = _check(x, v, m, kind, external)
    dt = p.dt_frame / p.substeps
    for _ in range(p.substeps):
        x, v = substep(x, v, m, kind, p, dt, external, backend)
    return x, v
