"""The object stage of the optimisation: Gauss–Newton steps on the objects' paths with the air
held fixed.

Why: in E the objects' transitions dominate (at paper scale ~96 % of the SPH residual of the
plan), and each object's residual is a chain along time — a change at one frame reaches the
next frame only — on which first-order steps over all particles crawl (condition number grows
with the square of the frame count).  For one object with the gas held fixed, the chain is a
small nonlinear least-squares problem with a banded Jacobian (6 unknowns per frame), which
Gauss–Newton solves in a few iterations.

The object model of one frame j−1 → j (the SPH predictor restricted to one rigid cluster, gas
frozen at frame j−1): ``substeps`` symplectic Euler substeps of

    u ← u + δt (g + f_ext + mean_p k |w_p − u| (w_p − u)),   c ← c + δt u,

c and u the cluster's centre and velocity, w_p the air velocity at particle p (Shepard average
of the gas velocities of frame j−1 over the kernel support, as the predictor's drag takes it),
f_ext the force field on the cluster at frame j−1, and the walls' clamp of the predictor.  The
pressure and viscosity forces of the gas on the cluster, and the drag's reaction on the gas, are
not in the model; they enter through a defect correction: the step's predictions are the true
SPH predictions at the current iterate plus the change of the model,

    x̃ʲ(c, u) = x̃ʲ_SPH + model(cʲ⁻¹, uʲ⁻¹) − model(cʲ⁻¹₀, uʲ⁻¹₀),

so the model is exact at the current iterate and only its derivative is approximate.  The
least-squares problem per object, over the free centres and velocities of every frame (frames
with an exact position or velocity constraint keep theirs), is the object's share of E:
c1 E_x + c2 E_v over its particles and E_c (c3 c32 the temporal part; c3 c31 the spatial part with
every other velocity held, below), within a trust region (a box of ``trust_x``
metres and ``trust_v`` m/s about the current iterate, because the air is frozen at the
current positions, intersected with the boxes inscribed in the balls of radius > 0 — the planned
path's and the user's — so the step keeps to them without being cut by the projection).  scipy's ``least_squares`` (trust-region reflective, the Jacobian by finite
differences over its band, grouped so ~8 frames' columns share one evaluation) solves it.

E_c's spatial part, for a rigid cluster moving with velocity u in frame j and everything else
held: each row r = v − A v of the frame's averaging operator A that reads the cluster is affine in
u — the cluster's own rows (1 − a) u − b, a the weight of the cluster's own particles in the
row, b the average of the others; a neighbour's row α − β u — so their sum of squares is
Q |u − ū|² plus a constant, one residual row sqrt(c3 c31 Q) (u − ū) per frame (``spatial_targets``,
checked against E_c itself in the tests).  Q and ū are computed once per stage from the
velocities at its start.

The candidate (every object's new path, other constraints projected) is a step of the
optimisation only if the exact E (SPH predictor, all terms) decreases; the solver checks that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ..sph.kernels import kernel
from .constraints import ConstraintSet
from .terms import temporal_mean_operator


def air_velocities(X: np.ndarray, V: np.ndarray, kind: np.ndarray, rows: np.ndarray, h: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Shepard air velocity (frames − 1, len(rows), 3) at the particles ``rows`` of frames
    0 .. F−2 from the gas (kind 0) of the same frame, over the kernel support 2h, and whether any
    gas was in reach (frames − 1, len(rows)).  Without gas, all zeros and False."""
    F = len(X)
    gas = np.flatnonzero(kind == 0)
    W = np.zeros((F - 1, len(rows), 3))
    ok = np.zeros((F - 1, len(rows)), bool)
    if gas.size == 0:
        return W, ok
    for j in range(F - 1):
        xg, vg = X[j, gas], V[j, gas]
        pts = X[j, rows]
        near = cKDTree(pts).query_ball_tree(cKDTree(xg), 2 * h)
        for i, nb in enumerate(near):
            if not nb:
                continue
            w = kernel(np.linalg.norm(xg[nb] - pts[i], axis=1), h)
            s = float(w.sum())
            if s > 0:
                W[j, i] = w @ vg[nb] / s
                ok[j, i] = True
    return W, ok


def spatial_targets(spatial, V: np.ndarray, members: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """E_c's spatial part as seen by each rigid cluster (module docstring): for object o and frame
    j, the weight Q[o, j] and target ū[o, j] (m/s) with Σ_rows |v − A v|² = Q |u − ū|² + const over
    the rows that read the cluster, u its velocity.  ``spatial[j]``: frame j's averaging operator
    (csr, rows without neighbours empty); members: each object's particle indices (contiguous)."""
    F = len(V)
    Q = np.zeros((len(members), F))
    U = np.zeros((len(members), F, 3))
    for j in range(F):
        A = spatial[j]
        has = np.diff(A.indptr) > 0
        Vj = V[j]
        Av = A @ Vj
        C = A.tocsc()
        for o, R in enumerate(members):
            lo, hi = int(R[0]), int(R[-1]) + 1
            a, b = C.indptr[lo], C.indptr[hi]
            rows, vals = C.indices[a:b], C.data[a:b]
            cols = np.repeat(np.arange(lo, hi), np.diff(C.indptr[lo:hi + 1]))
            touched, inv = np.unique(rows, return_inverse=True)
            s_w = np.bincount(inv, weights=vals, minlength=touched.size)
            own = np.stack([np.bincount(inv, weights=vals * Vj[cols, d], minlength=touched.size)
                            for d in range(3)], axis=1)
            rest = Av[touched] - own  # each touched row's average over the others
            mine = (touched >= lo) & (touched < hi)
            # the cluster's rows (those with own neighbours; below, those without)
            coef_own = 1.0 - s_w[mine]
            q = float(np.sum(coef_own ** 2))
            lin = (coef_own[:, None] * rest[mine]).sum(axis=0)
            alone = np.setdiff1d(np.arange(lo, hi)[has[lo:hi]], touched)
            q += float(alone.size)
            lin += Av[alone].sum(axis=0)
            # the neighbours' rows: r = (v_g − rest_g) − β u
            beta = s_w[~mine]
            alpha = Vj[touched[~mine]] - rest[~mine]
            q += float(np.sum(beta ** 2))
            lin += (beta[:, None] * alpha).sum(axis=0)
            Q[o, j] = q
            U[o, j] = lin / q if q > 0 else 0.0
    return Q, U


SAME_FIELD = object()  # object_step's default: the predictions were made under ``external`` itself


@dataclass
class ObjectStepResult:
    X: np.ndarray
    V: np.ndarray
    model_before: float  # Σ over objects of the model's cost at the current iterate
    model_after: float
    max_move: float  # largest change of any centre, m


def _ball_boxes(cs: ConstraintSet, o: int, F: int) -> tuple[np.ndarray, ...]:
    """Per frame, the box inscribed in every ball of radius > 0 on object o's centre
    (positions) and velocity: lower and upper bounds (F, 3) each, ±inf where there is none."""
    out = [np.full((F, 3), -np.inf), np.full((F, 3), np.inf), np.full((F, 3), -np.inf), np.full((F, 3), np.inf)]
    for b in cs.balls:
        if b.object == o and b.radius > 0 and 0 <= b.frame < F:
            k = 0 if b.kind == "position" else 2
            half = b.radius / np.sqrt(3.0)
            out[k][b.frame] = np.maximum(out[k][b.frame], b.target - half)
            out[k + 1][b.frame] = np.minimum(out[k + 1][b.frame], b.target + half)
    return tuple(out)


def _fixed_frames(cs: ConstraintSet, o: int, F: int) -> tuple[np.ndarray, np.ndarray]:
    pos = np.zeros(F, bool)
    vel = np.zeros(F, bool)
    for b in cs.balls:
        if b.object == o and b.radius == 0 and 0 <= b.frame < F:
            (pos if b.kind == "position" else vel)[b.frame] = True
    return pos, vel


def object_step(problem, X: np.ndarray, V: np.ndarray, predicted: dict[int, tuple[np.ndarray, np.ndarray]],
                external: list[np.ndarray] | None, weights: dict[str, float], c32: float, w: int,
                hard: ConstraintSet, project: ConstraintSet, *, trust_x: float = 0.05, trust_v: float = 0.3,
                iterations: int = 3, spatial: tuple[np.ndarray, np.ndarray] | None = None,
                c31: float = 0.0, external_base=SAME_FIELD) -> ObjectStepResult:
    """One Gauss–Newton candidate for every object's path (module docstring).

    predicted[j] = (x̃ʲ, ṽʲ) of the object particles (rows ``np.concatenate(problem.members)``)
    from the SPH predictor at the current X, V (frames j = 1 … F−1); external: the field per
    frame (as the predictor takes it) or None; weights: E's weights; c32, w: E_c's temporal
    share and half-window; hard: the constraints whose radius-0 members fix frames; project:
    the constraints the candidate is projected onto (hard ones and the planned path's balls);
    spatial: ``spatial_targets`` of the current velocities (None: no spatial part), with E_c's
    spatial share c31; external_base: the field ``predicted`` was made under (a list or None) when
    it is not ``external`` (a refitted field tried with this candidate: the model's change from that
    field to this one corrects the predictions, so one exact evaluation judges both)."""
    p = problem.params
    F = len(X)
    dt = p.dt_frame
    dts = dt / p.substeps
    g = np.asarray(p.gravity, float)
    rows = np.concatenate(problem.members)
    air, ok = air_velocities(X, V, problem.kind, rows, p.h)
    T = temporal_mean_operator(F, w).tocsr()
    has_t = T.getnnz(axis=1) > 0
    lo_box = hi_box = None
    if p.box is not None:
        lo_box, hi_box = (np.asarray(a, float) for a in p.box)
    Xn, Vn = X.copy(), V.copy()
    before = after = 0.0
    moved = 0.0
    start = 0
    for o, idx in enumerate(problem.members):
        P = len(idx)
        sel = slice(start, start + P)
        start += P
        wt = problem.constraints.weights[o]
        k = p.drag[o] if o < len(p.drag) else 0.0
        c = np.einsum("k,fkd->fd", wt, X[:, idx])
        u = np.einsum("k,fkd->fd", wt, V[:, idx])
        Wp, okp = air[:, sel], ok[:, sel].astype(float)[..., None]
        ext = _cluster_field(external, wt, idx, F)
        ext0 = ext if external_base is SAME_FIELD else _cluster_field(external_base, wt, idx, F)
        bx = np.stack([wt @ predicted[j][0][sel] for j in range(1, F)])
        bv = np.stack([wt @ predicted[j][1][sel] for j in range(1, F)])
        lo = hi = None
        if lo_box is not None:
            off = X[0, idx] - c[0]
            lo, hi = lo_box - off.min(axis=0), hi_box - off.max(axis=0)

        def model(c0, u0, ext=ext):
            cc, uu = c0.copy(), u0.copy()
            for _ in range(p.substeps):
                slip = Wp - uu[:, None, :]
                drag = (k * np.linalg.norm(slip, axis=2, keepdims=True) * slip * okp).mean(axis=1)
                uu = uu + dts * (g + ext + drag)
                cc = cc + dts * uu
                if lo is not None:
                    below, above = cc < lo, cc > hi
                    cc = np.clip(cc, lo, hi)
                    uu = np.where((below & (uu < 0)) | (above & (uu > 0)), 0.0, uu)
            return cc, uu

        m0x, m0v = model(c[:-1], u[:-1], ext0)
        fix_c, fix_u = _fixed_frames(hard, o, F)
        fix_c[0] = fix_u[0] = True  # frame 0 has no transition into it: the start state stays
        ci, ui = np.flatnonzero(~fix_c), np.flatnonzero(~fix_u)
        if ci.size + ui.size == 0:
            continue
        sx, sv, st = np.sqrt(P * weights["E_x"]), np.sqrt(P * weights["E_v"]), np.sqrt(P * weights["E_c"] * c32)
        if spatial is not None:
            ss = np.sqrt(weights["E_c"] * c31 * spatial[0][o])[:, None]
            ubar = spatial[1][o]
        else:
            ss, ubar = np.zeros((F, 1)), np.zeros((F, 3))

        def unpack(z, ci=ci, ui=ui, c=c, u=u):
            cc, uu = c.copy(), u.copy()
            cc[ci] = z[:3 * ci.size].reshape(-1, 3)
            uu[ui] = z[3 * ci.size:].reshape(-1, 3)
            return cc, uu

        def residual(z, unpack=unpack, model=model, bx=bx, bv=bv, m0x=m0x, m0v=m0v, sx=sx, sv=sv, st=st,
                     ss=ss, ubar=ubar):
            cc, uu = unpack(z)
            mx, mv = model(cc[:-1], uu[:-1])
            rx = bx + mx - m0x - cc[1:]
            rv = bv + mv - m0v - uu[1:]
            rt = np.where(has_t[:, None], uu - T @ uu, 0.0)
            return np.concatenate([sx * rx.ravel(), sv * rv.ravel(), st * rt.ravel(), (ss * (uu - ubar)).ravel()])

        S = _sparsity(F, ci, ui, T)
        z0 = np.concatenate([c[ci].ravel(), u[ui].ravel()])
        r0 = residual(z0)
        d = np.concatenate([np.full(3 * ci.size, trust_x), np.full(3 * ui.size, trust_v)])
        clo, chi, ulo, uhi = _ball_boxes(project, o, F)
        lb = np.maximum(z0 - d, np.concatenate([clo[ci].ravel(), ulo[ui].ravel()]))
        ub = np.minimum(z0 + d, np.concatenate([chi[ci].ravel(), uhi[ui].ravel()]))
        # the iterate lies in its balls but maybe outside their inscribed boxes: widen to it
        lb, ub = np.minimum(lb, z0), np.maximum(ub, z0)
        # a bound equal to the start blocks trf (it needs a strictly feasible start): nudge
        tiny = 1e-12 * np.maximum(1.0, np.abs(z0))
        lb, ub = np.minimum(lb, z0 - tiny), np.maximum(ub, z0 + tiny)
        sol = least_squares(residual, z0, jac_sparsity=S, bounds=(lb, ub), method="trf",
                            max_nfev=max(1, int(iterations)), x_scale="jac", tr_solver="lsmr")
        before += float(r0 @ r0)
        after += float(sol.fun @ sol.fun)
        cc, uu = unpack(sol.x)
        moved = max(moved, float(np.max(np.abs(cc - c), initial=0.0)))
        Xn[:, idx] += (cc - c)[:, None, :]
        Vn[:, idx] += (uu - u)[:, None, :]
    Xn, Vn = project.project(Xn, Vn)
    return ObjectStepResult(Xn, Vn, before, after, moved)


def _cluster_field(external: list[np.ndarray] | None, wt: np.ndarray, idx: np.ndarray, F: int) -> np.ndarray:
    """The field on one cluster's centre per transition j = 1 … F−1 (its particles' mass-weighted mean)."""
    if external is None:
        return np.zeros((F - 1, 3))
    return np.stack([wt @ external[j][idx] for j in range(1, F)])


def _sparsity(F: int, ci: np.ndarray, ui: np.ndarray, T: sp.csr_matrix) -> sp.csr_matrix:
    """Which unknowns each residual row reads: transition j reads frames j−1 and j; the temporal
    row of frame j reads the frames of its window."""
    col_c = np.full(F, -1)
    col_c[ci] = 3 * np.arange(ci.size)
    col_u = np.full(F, -1)
    col_u[ui] = 3 * ci.size + 3 * np.arange(ui.size)
    rows, cols = [], []

    def dep(r0: int, frames) -> None:
        for f in frames:
            for base in (col_c[f], col_u[f]):
                if base >= 0:
                    for a in range(3):
                        rows.extend([r0 + a] * 3)
                        cols.extend([base, base + 1, base + 2])

    for j in range(1, F):
        dep(3 * (j - 1), (j - 1, j))
        dep(3 * (F - 1) + 3 * (j - 1), (j - 1, j))
    for j in range(F):
        dep(6 * (F - 1) + 3 * j, [j, *T.indices[T.indptr[j]:T.indptr[j + 1]]])
    for j in range(F):  # the spatial row of frame j reads its velocity only
        if col_u[j] >= 0:
            for a in range(3):
                rows.append(6 * (F - 1) + 3 * F + 3 * j + a)
                cols.append(col_u[j] + a)
    n = 3 * (ci.size + ui.size)
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(6 * (F - 1) + 6 * F, n))


__all__ = ["ObjectStepResult", "air_velocities", "object_step", "spatial_targets"]
