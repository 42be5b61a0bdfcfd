"""The spacetime solver (§5): minimise E = c1 E_x + c2 E_v + c3 E_c over all particle
positions and velocities, subject to the hard constraints, alternating with vortex fitting.

Outer passes (§5: "we alternate these two stages a few times"):
1. force stage — estimate the forces the current motion needs beyond SPH and gravity (from the
   predictions E was last evaluated with), fit the parametric spacetime vortex to them on every
   object stretch annotated ``vortex`` (at least ``min_vortex_frames`` frames), keep those that
   fit the objects' needs together (``select_vortices``), fit the wind lattice to the rest, and
   keep that field if it lowers E — tried together with the first object candidate, so one
   exact evaluation judges both;
2. object stage — up to ``object_rounds`` Gauss–Newton candidates on the objects' paths with
   the air held fixed (``objectstep``, a trust region that follows the candidates), each kept
   only if E falls;
3. window stage (off by default) — ``iterations`` steps of a projected method per window.
The passes end once one without the planned path's balls lowers E by less than ``tol``
(converged), or after ``outer`` passes.
Throughout, the planned path's influence acts as position balls of growing radius (dropped once
large, §5), the hard constraints are projected last so they always hold, and with a style score
the style guard (:class:`StyleGuard`) accepts no iterate whose paths leave the style.

Two methods, both monotone (an iterate is accepted only if E decreases, so E never increases):
``pgd`` — projected gradient with Barzilai–Borwein steps and backtracking;
``lbfgs`` — projected L-BFGS: the two-loop direction from the last ``memory`` accepted steps,
backtracked along the projected path (scipy's L-BFGS-B takes box bounds only, not the balls
of the constraints, hence the hand-written two-loop recursion).
Variable subsets (§5: "only optimize a subset of the variables at a time"): with ``window``
set, each window stage sweeps disjoint windows of frames in turn, a few steps each; the object
stage takes each object's variables in turn.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..fields import ForceField, SpacetimeVortex
from ..sph.neighbours import neighbour_pairs
from .airstage import air_candidate
from .constraints import ConstraintSet
from .objectstep import SAME_FIELD, object_step, spatial_targets
from .predictor import SPHPredictor
from .problem import OptimisationProblem
from .terms import SmoothnessTerm, spatial_mean_from_index_pairs
from .vortexfit import estimate_forces, fit_vortex, needed_forces
from .windfit import WindGrid, WindSystem


@dataclass
class OptimiseOptions:
    """Weights, schedule and method of the optimisation.

    c1: weight of E_x; ``None`` means 1/Δt² (Δt the frame interval), so a position residual
    counts like the velocity residual that would cause it over one frame (with c1 = 1, E_x
    is ~1000× smaller than E_v at 30 fps and the optimiser would trade physical velocities for
    position jumps at almost no cost).  window: frames per subset (§5's "a subset of the
    variables at a time"); ``None`` optimises all frames together.  iterations: accepted steps
    per window and outer pass at most.  rollout: try the projected forward sweep first in each
    window.  blowup_speed: a predicted speed above this (m/s), or twice the plan's fastest where
    that is more, or a non-finite state, rejects the step.
    """

    c1: float | None = None
    c2: float = 1.0
    c3: float = 0.1
    c31: float = 0.5
    c32: float = 0.5
    w: int = 3  # E_c temporal half-window, frames
    method: str = "lbfgs"
    outer: int = 3  # passes at most (earlier once converged, ``tol``; docs/design.md: why not to convergence)
    iterations: int = 0  # window steps per pass (0: no window sweeps; docs/design.md)
    window: int | None = 30
    memory: int = 8
    min_vortex_frames: int = 10
    max_vortex_residual: float = 0.98  # keep a fitted vortex only if its RMS misfit is below this share
    # (0.98: one that explains at least ~4 % of the stretch's force variance; the wind takes the rest)
    wind: bool = True  # fit the nonparametric wind field (§5) with the vortices
    wind_nodes: int | None = None  # lattice nodes per axis; None: spaced like the gas (wind_lattice_nodes)
    wind_frames_per_node: int = 5
    wind_smoothness: float = 1e-3
    max_backtracks: int = 20
    rollout: bool = False
    path_radius: float = 0.05  # planned path's ball radius in the first pass, m (§5)
    path_growth: float = 4.0  # its growth per pass (5 cm, 20 cm, then dropped)
    path_drop: float = 0.5  # dropped once larger than this, m
    rollout_impulse: bool = True
    blowup_speed: float = 50.0
    object_rounds: int = 1  # Gauss-Newton candidates on the objects' paths per pass (objectstep; the
    # first is tried with the refitted field, the rest after it)
    object_iterations: int = 3  # least-squares evaluations of each candidate's solve
    object_trust: float = 0.05  # first trust region of a candidate: metres on centres ...
    object_trust_velocity: float = 0.3  # ... and m/s on velocities (scaled with the centres' from then on)
    object_trust_max: float = 0.8  # the trust region grows up to this (m) while candidates go as modelled
    object_min_gain: float = 0.01  # no further candidate this pass once one lowers E by less than this share
    # m/s²: an object candidate that raises some frame's acceleration by more than this, to more than
    # twice this, is solved again with bounds that open along time no faster than it allows (objectstep.adds_snap,
    # funnel_bounds): a frame held tighter than its neighbours (a keyframe's ball, an exact
    # constraint) then bends the step instead of leaving a one-frame kink; 0: never
    object_step_acceleration: float = 9.81
    tol: float = 0.01  # converged: a pass without the planned path's balls lowers E by less than this share
    # the lasting style term E_s = Σ |object centre − planned centre|² (m²), weight c4 (1/s² per
    # particle-equivalent, docs/design.md): the plan's motion is the style; E_s keeps the optimised
    # paths near it at any number of passes, where the path's balls (above) hold only the first ones
    c4: float = 0.05
    # its companion on velocities, E_u = Σ |object velocity − planned velocity|² ((m/s)², weight c5):
    # the plan's speeds, whose spread the database's flows gave it
    c5: float = 0.0
    # the force field bounded to what the database's flows were simulated under (RandomForces): a
    # fitted vortex's peak acceleration and each wind node's, m/s² (None: unbounded)
    vortex_peak: float | None = 2.5
    wind_bound: float | None = 1.2
    vortices_first: bool = True  # §5: vortices where the plan has vortex stretches, the wind for the rest only
    select_vortices: bool = True  # keep the fitted vortices that lower the misfit at the objects (select_vortices)
    # the whole field's 99th percentile at the object particles at most this (m/s²): overlapping
    # vortices, each within vortex_peak, and the wind can add up; the field is scaled down to it
    field_p99: float | None = 2.5
    # E_c's spatial part over the air alone (the gas particles' velocities against their gas
    # neighbours'): a leaf settles through the air at its own terminal speed, which is its drag's
    # business (E_x, E_v), not a roughness of the air's velocity field (docs/design.md); False: every
    # particle against all its neighbours, objects included (the paper's Eq. 4 read literally)
    smooth_air_only: bool = True
    # the window steps' preconditioner on the objects' gradient, (I + λL)⁻¹ along time (time_smoother):
    # λ in frames², 0: plain gradient steps
    time_smoothing: float = 8.0
    # the style guard (docs/design.md): with a style score given to optimise (run_optimisation gives
    # the plausibility goals against the style database), no iterate is accepted whose objects'
    # paths score above max(style_guard_limit, the plan's score); an object candidate that would is
    # cut back.  style_guard_speed: the share of the speed goals (KS D of speed, median speed) the
    # score lets the optimised path use, since the rotate stage's flight adds to the KS D of speed
    # (docs/design.md: why 0.75)
    style_guard: bool = True
    style_guard_limit: float = 1.0
    style_guard_speed: float = 0.75
    # the air stage (spacetime.airstage, docs/design.md): in every pass, the gas is set
    # moving to carry the objects (the air each one's residual asks for, spread over air_sigma m and
    # air_sigma_t s, made divergence-free, the gas steered toward it within air_tau s by at most
    # air_steer_max m/s²) and kept only if E, with the field refitted to it, is lower.  None (the
    # default): on where the scene has a group carried by one air (``air = "shared"``, planned as
    # tracers of one database flow), off elsewhere: it pays only where nearby objects move like one
    # air (docs/design.md, "What bounds the SPH residual" and "Groups carried by one air")
    air_stage: bool | None = None
    air_sigma: float = 0.35
    air_sigma_t: float = 0.3
    air_tau: float = 0.15
    air_steer_max: float = 2.5

    def __post_init__(self) -> None:
        if self.method not in ("pgd", "lbfgs"):
            raise ValueError(f"method {self.method!r}: expected 'pgd' or 'lbfgs'")
        if self.iterations < 0 or self.outer < 0 or self.object_rounds < 0:
            raise ValueError(f"iterations, outer and object_rounds must be >= 0, got {self.iterations}, "
                             f"{self.outer}, {self.object_rounds}")
        if not 0.0 <= self.tol < 1.0:
            raise ValueError(f"tol must be in [0, 1), got {self.tol}")
        if self.window is not None and self.window < 1:
            raise ValueError(f"window must be None or >= 1 frame, got {self.window}")
        for name in ("air_sigma", "air_sigma_t", "air_tau", "air_steer_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.object_step_acceleration >= 0:
            raise ValueError(f"object_step_acceleration must be >= 0 m/s², got {self.object_step_acceleration}")

    def weights(self, dt_frame: float) -> dict[str, float]:
        """The weights of E's terms, with c1 = 1/Δt² when not given."""
        c1 = self.c1 if self.c1 is not None else 1.0 / dt_frame ** 2
        return {"E_x": c1, "E_v": self.c2, "E_c": self.c3, "E_s": self.c4, "E_u": self.c5}


@dataclass
class OptimiseResult:
    X: np.ndarray
    V: np.ndarray
    cost: list[float]
    terms: list[dict]
    constraint_error: list[float]
    vortices: list[SpacetimeVortex]
    seconds: float
    iterations: int
    interrupted: bool = False
    outer_reached: int = 0  # the outer pass running when the optimisation ended
    notes: list[str] = field(default_factory=list)
    rejected_steps: int = 0  # trial steps rejected because SPH blew up (non-finite or too fast)
    accepted_rollouts: int = 0
    pass_starts: list[int] = field(default_factory=list)  # indices into cost where an outer pass began
    wind: "WindGrid | None" = None
    accepted_fields: int = 0  # force-field refits that lowered E and were kept
    accepted_object_steps: int = 0  # object-stage candidates that lowered E and were kept
    converged: bool = False  # a pass with the final constraints lowered E by less than ``tol``
    style_guard: dict | None = None  # the guard's limit, scores and cuts (None: no guard)
    accepted_air_steps: int = 0  # air-stage candidates that, with their refitted field, lowered E
    air: list[dict] = field(default_factory=list)  # each air-stage candidate's figures and whether it was kept
    state: "SolverState | None" = None  # the last stage boundary's whole state (a checkpoint resumes from it)


class NeighbourOperators:
    """E_c's spatial averaging operators, one per frame, built on demand from a fixed copy of
    the positions (so they stay the same operators however often they are rebuilt) and kept
    for the last ``keep`` frames asked for: memory follows the window being optimised, not the
    sequence (all 300 operators of the paper-scale problem would take ~0.8 GB)."""

    def __init__(self, X: np.ndarray, radius: float, keep: int = 64, only: np.ndarray | None = None):
        """``only`` (n,) bool: the particles whose velocities form the field (the pairs between two of
        them; the others get no spatial row and are no one's neighbour); None: every particle."""
        self.X, self.radius, self.keep = X.copy(), float(radius), int(keep)
        self.only = None if only is None else np.asarray(only, bool)
        self._cache: dict[int, object] = {}

    def __len__(self) -> int:
        return len(self.X)

    def __getitem__(self, f: int):
        op = self._cache.get(f)
        if op is None:
            pi, pj = neighbour_pairs(self.X[f], self.radius)
            if self.only is not None:
                keep = self.only[pi] & self.only[pj]
                pi, pj = pi[keep], pj[keep]
            op = spatial_mean_from_index_pairs(pi, pj, self.X.shape[1])
            self._cache[f] = op
            while len(self._cache) > self.keep:
                self._cache.pop(next(iter(self._cache)))
        return op


class Objective:
    """E and its gradient for the current external field and neighbour sets, over all frames
    (``__call__``) or over the terms that depend on one window of frames (``window``)."""

    def __init__(self, problem: OptimisationProblem, opts: OptimiseOptions, external: list[np.ndarray] | None,
                 cache_frames: int = 1):
        self.p, self.o = problem, opts
        ext = (lambda j: external[j]) if external is not None else None
        self.external = external
        self.kept: dict = {}  # object predictions of the last full evaluation (the object stage's base)
        self.predicted_v: np.ndarray | None = None  # every particle's ṽ of that evaluation (None: stale)
        self.object_rows = np.concatenate(problem.members) if problem.members else np.zeros(0, np.int64)
        self.predictor = SPHPredictor(problem.m, problem.kind, problem.params, external=ext,
                                      cache_frames=cache_frames)
        self.smooth: SmoothnessTerm | None = None
        self.w = opts.weights(problem.params.dt_frame)
        lo, hi = (np.asarray(a, float) for a in problem.scene.domain)
        reach = 10.0 * float(np.max(hi - lo))
        self._bounds = (lo - reach, hi + reach)
        # a start the scene itself makes fast (a pair of constraints that no motion can meet, an
        # 80 m/s jump between two frames) is not a blow-up: the cap is twice its fastest speed
        # where that is above blowup_speed, so the optimisation can still find the best compromise
        v0 = np.asarray(problem.V0, float)
        fastest = float(np.max(np.abs(v0[np.isfinite(v0)]), initial=0.0))
        self._speed_cap = max(float(opts.blowup_speed), 2.0 * fastest)
        self.rejected = 0

    def style_term(self, Xw: np.ndarray, a: int, gX: np.ndarray | None = None, velocities: bool = False) -> float:
        """E_s over frames a .. a + len(Xw) − 1: Σ over objects and frames of |centre − planned
        centre|² (m²); with ``velocities`` E_u, the same of the centres' velocities against the
        plan's ((m/s)², Xw then holds velocities).  With ``gX`` (shaped like Xw) adds the term's
        weight times its gradient in place."""
        p = self.p
        total = 0.0
        planned = (p.planned_velocities if velocities else p.planned)[a:a + len(Xw)]
        weight = self.w["E_u" if velocities else "E_s"]
        for o, idx in enumerate(p.members):
            w = p.constraints.weights[o]
            d = np.einsum("k,fkd->fd", w, Xw[:, idx]) - planned[:, o]
            total += float(np.sum(d * d))
            if gX is not None and weight:
                gX[:, idx] += 2 * weight * w[None, :, None] * d[:, None, :]
        return total

    def refresh_neighbours(self, X: np.ndarray, keep: int = 64) -> None:
        """E_c's neighbour sets from positions X (every particle within the SPH support 2h; with
        ``smooth_air_only`` the gas particles only: the spatial part is the air's field)."""
        only = (self.p.kind == 0) if self.o.smooth_air_only else None
        self.smooth = SmoothnessTerm(NeighbourOperators(X, 2 * self.p.params.h, keep, only), self.o.w, self.o.c31,
                                     self.o.c32)

    def weighted(self, parts: dict) -> float:
        return sum(self.w[k] * parts[k] for k in self.w)

    def sane(self, x: np.ndarray, v: np.ndarray) -> bool:
        """A state the predictor can take: finite, inside a generous box, slower than blow-up."""
        lo, hi = self._bounds
        return bool(np.all(np.isfinite(x)) and np.all(np.isfinite(v)) and np.all(x > lo) and np.all(x < hi)
                    and float(np.max(np.abs(v), initial=0.0)) <= self._speed_cap)

    def window(self, X: np.ndarray, V: np.ndarray, a: int, b: int) -> "WindowCost":
        return WindowCost(self, X, V, a, b)

    def __call__(self, X: np.ndarray, V: np.ndarray):
        """(E, dE/dX, dE/dV, {term: value}) over all frames; E = inf if SPH blows up."""
        return self.window(X, V, 0, len(X) - 1).evaluate(X, V)


class WindowCost:
    """The terms of E that depend on frames a..b (inclusive), as a function of those frames'
    states; the other frames are read from X, V (held fixed).  E_x and E_v of the transitions
    a → a+1 … b+1 (the transition into frame a from a−1 too), E_c's ``local`` part.  The other
    terms of E do not change when only frames a..b do, so a decrease of this cost is the same
    decrease of E, and one evaluation costs b − a + 2 SPH frames instead of all of them."""

    def __init__(self, obj: Objective, X: np.ndarray, V: np.ndarray, a: int, b: int):
        F = len(X)
        if not (0 <= a <= b < F):
            raise ValueError(f"window {a}..{b} outside frames 0..{F - 1}")
        self.obj, self.X, self.V, self.a, self.b = obj, X, V, a, b
        self.transitions = range(max(a, 1), min(b + 1, F - 1) + 1)
        self.lo, self.hi = obj.smooth.window_range(a, b)

    def _state(self, Xw, Vw, f):
        return (Xw[f - self.a], Vw[f - self.a]) if self.a <= f <= self.b else (self.X[f], self.V[f])

    def evaluate(self, Xw: np.ndarray, Vw: np.ndarray, grad: bool = True, keep: dict | None = None,
                 velocities: np.ndarray | None = None):
        """(cost, dcost/dXw, dcost/dVw, {term: local value}); cost inf when SPH blows up.
        ``keep``: a dict that receives, per transition j, the predicted positions and velocities
        of the object particles (rows ``np.concatenate(members)``), for the object stage.
        ``velocities``: an array shaped like V that receives ṽʲ of every particle at each
        transition j (the force stage's estimate of the needed forces reads it)."""
        obj, a, b = self.obj, self.a, self.b
        pred, c1, c2 = obj.predictor, obj.w["E_x"], obj.w["E_v"]
        gX, gV = np.zeros_like(Xw), np.zeros_like(Vw)
        ex = ev = 0.0
        bad = (np.inf, gX, gV, {"E_x": np.inf, "E_v": np.inf, "E_c": np.inf, "E_s": np.inf, "E_u": np.inf})
        for j in self.transitions:
            x0, v0 = self._state(Xw, Vw, j - 1)
            x1, v1 = self._state(Xw, Vw, j)
            if not obj.sane(x0, v0):
                obj.rejected += 1
                return bad
            try:
                xt, vt = pred(x0, v0, j)
            except (ValueError, FloatingPointError, ZeroDivisionError):
                obj.rejected += 1
                return bad
            if not obj.sane(xt, vt):
                obj.rejected += 1
                return bad
            if keep is not None:
                keep[j] = (xt[obj.object_rows], vt[obj.object_rows])
            if velocities is not None:
                velocities[j] = vt
            rx, rv = xt - x1, vt - v1
            held = obj.p.held_particles(j)
            if held is not None:  # lying on the ground: held by a contact force the SPH model lacks
                rx[held] = 0.0
                rv[held] = 0.0
            ex += float(np.sum(rx * rx))
            ev += float(np.sum(rv * rv))
            if not grad:
                continue
            if a <= j <= b:
                gX[j - a] -= 2 * c1 * rx
                gV[j - a] -= 2 * c2 * rv
            if a <= j - 1 <= b:
                gx, gv = pred.vjp(x0, v0, j, 2 * c1 * rx, 2 * c2 * rv)
                gX[j - 1 - a] += gx
                gV[j - 1 - a] += gv
        Vs = self.V[self.lo:self.hi].copy()
        Vs[a - self.lo:b - self.lo + 1] = Vw
        ec, gc = obj.smooth.local(Vs, self.lo, a, b)
        es = obj.style_term(Xw, a, gX if grad else None)
        eu = obj.style_term(Vw, a, gV if grad else None, velocities=True)
        parts = {"E_x": ex, "E_v": ev, "E_c": ec, "E_s": es, "E_u": eu}
        e = obj.weighted(parts)
        if grad:
            gV += obj.w["E_c"] * gc
            if not (np.isfinite(e) and np.all(np.isfinite(gX)) and np.all(np.isfinite(gV))):
                obj.rejected += 1
                return bad
        return e, gX, gV, parts

    def rollout(self, Xw: np.ndarray, Vw: np.ndarray, cs: ConstraintSet):
        """The projected forward sweep: each frame of the window in turn becomes the SPH
        prediction from the frame before, projected onto its constraints.  This minimises the
        transition into each frame over that frame alone (the projection is the closest point
        of the constraint set to the prediction); it is a candidate step, accepted only if it
        lowers E.  Returns None if SPH blows up on the way."""
        Xr, Vr = Xw.copy(), Vw.copy()
        a = self.a
        for f in range(max(a, 1), self.b + 1):
            x0, v0 = self._state(Xr, Vr, f - 1)
            if not self.obj.sane(x0, v0):
                return None
            try:
                xt, vt = self.obj.predictor(x0, v0, f)
            except (ValueError, FloatingPointError, ZeroDivisionError):
                return None
            xp, _ = cs.project_frame(xt, vt, f)
            if self.obj.o.rollout_impulse:
                # the projection acts as an impulse: the velocity takes the displacement over
                # one frame, so the next prediction continues along the constrained motion
                vt = vt + (xp - xt) / self.obj.p.params.dt_frame
            Xr[f - a], Vr[f - a] = cs.project_frame(xp, vt, f)
        return Xr, Vr


def vortex_stretches(annotations: np.ndarray, min_len: int) -> list[tuple[int, int, int]]:
    """(object, first, last) of runs of vortex-annotated frames."""
    out = []
    for o in range(annotations.shape[1]):
        a = np.concatenate([[0], annotations[:, o].astype(int), [0]])
        d = np.diff(a)
        for s, e in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
            if e - s >= min_len:
                out.append((o, int(s), int(e - 1)))
    return out


def fit_vortices(problem: OptimisationProblem, X: np.ndarray, V: np.ndarray, opts: OptimiseOptions,
                 previous: dict | None = None, forces: np.ndarray | None = None) -> list[SpacetimeVortex]:
    """The vortex stage: one vortex per annotated stretch, fitted to the estimated forces on the
    object's centre along it, kept when its fit converged and explains part of the force; where
    none did, the best of the fits along stretches of at least a second whose iterations ran out
    (docs/design.md).  ``previous``: the last pass's fits by stretch (object, first, last frame),
    each fit's warm start, updated in place with this pass's."""
    stretches = vortex_stretches(problem.annotations, opts.min_vortex_frames)
    if not stretches:
        return []
    F = forces if forces is not None else estimate_forces(X, V, problem.m, problem.kind, problem.params)
    dt = problem.params.dt_frame
    min_frames = int(round(problem.scene.fps))  # a second
    out, cut_short = [], []
    for o, a, b in stretches:
        idx, w = problem.members[o], problem.constraints.weights[o]
        frames = np.arange(max(a, 1), b + 1)
        pts = np.einsum("k,fkd->fd", w, X[frames][:, idx])
        force = np.einsum("k,fkd->fd", w, F[frames][:, idx])
        if len(frames) < 4 or not np.any(force):
            continue
        init = previous.get((o, a, b)) if previous is not None else None
        try:
            fit = fit_vortex(pts, frames * dt, force, init=init, domain=problem.scene.domain,
                             min_core=problem.params.h, max_peak=opts.vortex_peak)
        except ValueError:
            continue
        if previous is not None:
            previous[(o, a, b)] = fit.vortex
        if not (np.isfinite(fit.relative_residual) and fit.relative_residual < opts.max_vortex_residual):
            continue  # explains (almost) nothing of the needed force
        if fit.success:
            out.append(fit.vortex)
        elif b - a + 1 >= min_frames:
            cut_short.append((fit.relative_residual, fit.vortex))
    if not out and cut_short:
        # no fit converged: the best of those whose iterations ran out along a stretch of at least
        # a second (docs/design.md: kept alone, since many such fits crowd the wind out)
        out.append(min(cut_short, key=lambda rv: rv[0])[1])
    return out


def select_vortices(vortices: list[SpacetimeVortex], needed: np.ndarray, X: np.ndarray, dt: float
                    ) -> list[SpacetimeVortex]:
    """The fitted vortices that, together, fit the needed forces (frames, n, 3) at the particles
    X (frames, n, 3) better than without them: each is fitted to one object's stretch but acts on
    every object, whose needed force its field then adds to or takes from.  Greedy: in the order
    of their own gains, each is kept if it lowers Σ|needed − kept fields|² over frames ≥ 1; the
    first, the best, is kept whatever its gain (§5 gives the vortices priority: the wind takes
    what it leaves, and the exact E judges the field)."""
    if not vortices:
        return []
    R = needed[1:].copy()
    fields = [np.stack(external_field([v], X, dt)[1:]) for v in vortices]

    def gain(f):
        return 2.0 * float(np.sum(R * f)) - float(np.sum(f * f))

    order = sorted(range(len(vortices)), key=lambda i: -gain(fields[i]))
    out = []
    for i in order:
        f = fields[i]
        if gain(f) > 0 or not out:
            R -= f
            out.append(vortices[i])
    return out


def external_field(vortices: list[SpacetimeVortex], X: np.ndarray, dt: float,
                   wind: WindGrid | None = None) -> list[np.ndarray] | None:
    """Per frame j, the vortices' and the wind's acceleration at the particles' positions of
    frame j−1 (held fixed over the frame, as the predictor needs)."""
    if not vortices and wind is None:
        return None
    field = ForceField(list(vortices), [])
    out = [np.zeros_like(X[0])]
    for j in range(1, len(X)):
        t = (j - 1) * dt
        a = field.evaluate(X[j - 1], t) if vortices else np.zeros_like(X[j - 1])
        if wind is not None:
            a = a + wind.evaluate(X[j - 1], t)
        out.append(a)
    return out


# the relative residual of the wind solve that screens the vortices' candidate against the wind
# alone (refined to fit_wind's default if it is chosen): on the letters scene's plan the two
# candidates' misfits differ by 22 % (1.80e5 and 1.40e5 m²/s⁴), far above what a 1e-3 solve changes
SCREEN_RTOL = 1e-3


def wind_lattice_nodes(problem: OptimisationProblem) -> int:
    """Wind lattice nodes per axis by default: as far apart as the gas particles along the domain's
    longest side (15 in the 4 m box with the 4/14 m gas: nodes 0.286 m apart).  The field acts
    through the particles, so a finer lattice would resolve nothing the gas can carry; a coarser
    one spreads the force that holds a leaf over the still air around it (on the letters scene's
    plan, the first force stage's E with 9, 15 and 17 nodes: 4176, 1503, 1643; BENCHMARKS.md)."""
    lo, hi = (np.asarray(a, float) for a in problem.scene.domain)
    return max(2, int(round(float(np.max(hi - lo)) / problem.gas_spacing)) + 1)


def cap_field(problem: OptimisationProblem, X: np.ndarray, vortices: list[SpacetimeVortex], wind: WindGrid | None,
              bound: float) -> tuple[list[SpacetimeVortex], WindGrid | None] | None:
    """The field scaled (vortex strengths and wind values by one factor) so that the 99th percentile
    of its magnitude at the object particles, where the predictor applies it, is at most ``bound``
    m/s²; None when it already is (or there is no field)."""
    from dataclasses import replace

    if not vortices and wind is None:
        return None
    rows = np.concatenate(problem.members) if problem.members else np.zeros(0, np.int64)
    if not rows.size:
        return None
    field = external_field(vortices, X[:, rows], problem.params.dt_frame, wind)
    mags = np.linalg.norm(np.stack(field[1:]), axis=-1)
    p99 = float(np.percentile(mags, 99)) if mags.size else 0.0
    if p99 <= bound or p99 == 0.0:
        return None
    f = bound / p99
    vs = [replace(v, strength=v.strength * f) for v in vortices]
    wd = None if wind is None else WindGrid(wind.lower, wind.upper, wind.t_nodes, wind.values * f)
    return vs, wd


def _misfit(needed: np.ndarray, field: list[np.ndarray] | None) -> float:
    """Σ over frames j ≥ 1 and particles of |needed − field|² (m²/s⁴): what the field leaves of the
    forces the motion needs, the first-order E_v after it (times Δt²)."""
    if field is None:
        return float(np.sum(needed[1:] ** 2))
    return float(sum(np.sum((needed[j] - field[j]) ** 2) for j in range(1, len(needed))))


def _lbfgs_direction(g: np.ndarray, hist: list, precond: Callable[[np.ndarray], np.ndarray] | None = None
                     ) -> np.ndarray:
    """The two-loop recursion: −H g from the stored (s, y) pairs; ``precond`` (a symmetric
    positive definite P) makes the initial inverse Hessian γP instead of γI."""
    q = g.copy()
    coeffs = []
    for s, y in reversed(hist):
        rho = 1.0 / float(y @ s)
        a = rho * float(s @ q)
        q -= a * y
        coeffs.append((rho, a, s, y))
    s, y = hist[-1]
    if precond is None:
        q *= float(s @ y) / float(y @ y)
    else:
        q = precond(q) * (float(s @ y) / float(y @ precond(y)))
    for rho, a, s, y in reversed(coeffs):
        q += (a - rho * float(y @ q)) * s
    return -q


class _Totals:
    """E and its terms over all frames, kept up to date as windows change by adding the change
    of each window's local terms to the full evaluation made at the start of the pass."""

    def __init__(self, obj: Objective, parts: dict):
        self.obj, self.parts = obj, dict(parts)

    def update(self, old: dict, new: dict) -> None:
        for k in self.parts:
            self.parts[k] += new[k] - old[k]

    @property
    def value(self) -> float:
        return self.obj.weighted(self.parts)


def time_smoother(kind: np.ndarray, frames: int, shape: tuple, lam: float, cs: ConstraintSet | None = None,
                  first: int = 0) -> Callable[[np.ndarray], np.ndarray]:
    """The window steps' preconditioner P: on the object particles' components of a flat
    [positions, velocities] gradient of ``frames`` frames, (I + λL)⁻¹ along time (L the
    second-difference Laplacian with free ends, a banded solve); the gas's components unchanged;
    then the exact constraints' masking (``cs``), so P stays symmetric positive semi-definite and
    −P g a descent direction.  A first-order step moves each frame by its own gradient, which at
    30 fps puts frame-to-frame noise of a fraction of a millimetre on the paths — invisible, but
    the turning-angle curvature multiplies it by 1/step² (docs/design.md)."""
    from scipy.linalg import solve_banded

    objects = np.flatnonzero(np.asarray(kind) > 0)
    if lam <= 0 or frames < 3 or len(objects) == 0:
        return lambda g: g
    ab = np.zeros((3, frames))
    ab[0, 1:] = -lam
    ab[2, :-1] = -lam
    ab[1] = 1 + 2 * lam
    ab[1, [0, -1]] = 1 + lam
    size = int(np.prod(shape))

    def apply(g: np.ndarray) -> np.ndarray:
        out = g.copy()
        parts = [out[:size].reshape(shape), out[size:].reshape(shape)]
        for part in parts:
            sub = part[:, objects].reshape(frames, -1)
            part[:, objects] = solve_banded((1, 1), ab, sub).reshape(frames, len(objects), 3)
        if cs is not None:
            cs.mask_gradient(parts[0], parts[1], first=first)
        return out

    return apply


#: the first pass (0-based) whose force stage the air stage precedes: from the first, so that
#: the default three passes try it three times (letters25 carried by one air: 10.5x lower SPH
#: residual, where starting at the second pass gave 7.2x; docs/design.md)
AIR_FROM_PASS = 0

#: the share of ``field_p99`` kept free when a fitted field is capped (the objects' later moves)
FIELD_MARGIN = 0.02

#: the shares of a refused object candidate's step tried, in turn, by the style guard
STYLE_CUTS = (0.5, 0.25, 0.125)


class StyleGuard:
    """Holds the optimisation within the style (docs/design.md, "The style guard"): ``score``
    maps the objects' centres (frames, objects, 3) to the plausibility goals' score (at most 1
    where they all hold: :class:`featherfall.motion.plausibility.StyleScore`); an iterate is
    allowed when it scores at most ``limit`` = max(the given limit, the plan's score, the start's
    score), so a plan within the limit stays within it and one that is not gets no further from
    the style."""

    def __init__(self, score: Callable[[np.ndarray], float], problem: OptimisationProblem, X: np.ndarray,
                 limit: float = 1.0, restore: dict | None = None):
        self.score, self.problem = score, problem
        if restore is not None:  # a resumed run's guard: the limit and counters of the run it goes on
            for k in ("plan", "start", "limit", "cut", "refused", "refused_steps"):
                setattr(self, k, restore[k])
            return
        self.plan = float(score(problem.centres(problem.X0)))
        self.start = float(score(problem.centres(X)))
        self.limit = max(limit, self.plan, self.start)
        self.cut = self.refused = self.refused_steps = 0

    def state(self) -> dict:
        """The limit and counters (a checkpoint's part; ``restore`` takes it)."""
        return {k: getattr(self, k) for k in ("plan", "start", "limit", "cut", "refused", "refused_steps")}

    def deficit(self, X: np.ndarray, window: tuple[int, np.ndarray] | None = None) -> float:
        """Score of the iterate X, or of X with frames a.. replaced by ``window`` = (a, Xw)."""
        c = self.problem.centres(X)
        if window is not None:
            a, Xw = window
            c[a:a + len(Xw)] = self.problem.centres(Xw)
        return float(self.score(c))

    def allows(self, X: np.ndarray, window: tuple[int, np.ndarray] | None = None) -> bool:
        return self.deficit(X, window) <= self.limit

    def report(self, X: np.ndarray) -> dict:
        return {"limit": self.limit, "plan": self.plan, "start": self.start, "final": self.deficit(X),
                "cut_candidates": self.cut, "refused_candidates": self.refused,
                "refused_window_steps": self.refused_steps}


def _window_stage(obj: Objective, cs: ConstraintSet, X, V, a: int, b: int, opts: OptimiseOptions, steps: int,
                  totals: _Totals, record: Callable, stop: Callable[[], bool], counters: dict,
                  guard: StyleGuard | None = None) -> None:
    """Up to ``steps`` monotone projected steps on the states of frames a..b (X, V updated in
    place on every accepted step); the projected forward sweep is tried first.  With a ``guard``
    a step is accepted only if the guard allows it too (else it is backtracked like one that
    does not lower E)."""

    def styled(Xn) -> bool:
        if guard is None or guard.allows(X, (a, Xn)):
            return True
        guard.refused_steps += 1
        return False

    wc = obj.window(X, V, a, b)
    Xw, Vw = X[a:b + 1].copy(), V[a:b + 1].copy()
    e, gX, gV, parts = wc.evaluate(Xw, Vw)
    if not np.isfinite(e):
        return

    def accept(Xn, Vn, en, pn):
        nonlocal Xw, Vw, e, parts
        X[a:b + 1] = Xn
        V[a:b + 1] = Vn
        totals.update(parts, pn)
        Xw, Vw, e, parts = Xn, Vn, en, pn
        record(totals.value, totals.parts, X, V)

    if opts.rollout and not stop():
        cand = wc.rollout(Xw, Vw, cs)
        if cand is not None:
            en, gXn, gVn, pn = wc.evaluate(*cand)
            if np.isfinite(en) and en < e and styled(cand[0]):
                accept(cand[0], cand[1], en, pn)
                gX, gV = gXn, gVn
                counters["rollouts"] += 1
    cs.mask_gradient(gX, gV, first=a)
    size = Xw.size
    g = np.concatenate([gX.ravel(), gV.ravel()])
    # first step: the one that would halve this window's cost if it were linear along −g
    # (E is a sum of squares, so E/|g|² is the Gauss-Newton scale), then backtracking
    P = time_smoother(obj.p.kind, b - a + 1, Xw.shape, opts.time_smoothing, cs, a)
    alpha = 0.5 * e / max(float(g @ P(g)), 1e-300)
    hist: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(steps):
        if stop():
            break
        if opts.method == "lbfgs" and hist:
            d = _lbfgs_direction(g, hist, P)
            if float(d @ g) >= 0:
                d, hist = -P(g), []
                step = alpha
            else:
                step = 1.0
        else:
            d, step = -P(g), alpha
        first_try, accepted = True, False
        for _ in range(opts.max_backtracks):
            Xn, Vn = cs.project(Xw + step * d[:size].reshape(Xw.shape), Vw + step * d[size:].reshape(Vw.shape),
                                first=a)
            en, gXn, gVn, pn = wc.evaluate(Xn, Vn)
            if np.isfinite(en) and en < e and styled(Xn):
                accepted = True
                break
            step *= 0.5
            first_try = False
        if not accepted:
            break  # no decrease along the projected path: this window is converged for now
        cs.mask_gradient(gXn, gVn, first=a)
        gn = np.concatenate([gXn.ravel(), gVn.ravel()])
        s_vec = np.concatenate([(Xn - Xw).ravel(), (Vn - Vw).ravel()])
        y = gn - g
        sy = float(s_vec @ y)
        if sy > 1e-16 * float(s_vec @ s_vec):  # positive curvature: a Barzilai-Borwein step, an L-BFGS pair
            alpha = sy / float(y @ P(y))
            hist.append((s_vec, y))
            hist = hist[-opts.memory:]
        elif opts.method == "pgd" or not hist:
            # negative curvature along the step (E is not convex): the step was accepted, so try
            # a longer one next time, or keep the shorter one the backtracking found
            alpha = alpha * 2.0 if first_try else step
        accept(Xn, Vn, en, pn)
        g = gn


def _windows(frames: int, window: int | None) -> list[tuple[int, int]]:
    if not window or window >= frames:
        return [(0, frames - 1)]
    return [(a, min(frames - 1, a + window - 1)) for a in range(0, frames, window)]


def _interrupt_in_chain(exc: BaseException | None) -> bool:
    """Whether ``exc`` or one of its causes is a KeyboardInterrupt (Numba wraps one raised inside
    a compiled call's object-mode helpers in a SystemError)."""
    seen = 0
    while exc is not None and seen < 16:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


@contextmanager
def _deferred_ctrl_c():
    """Within the block, a first Ctrl-C only sets a flag (the yielded callable returns True from
    then on) so that the optimisation stops at its next check with a consistent iterate; a second
    one raises KeyboardInterrupt at once.  Outside the main thread it changes nothing."""
    flag = {"set": False}
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return

    def handler(signum, frame):
        if flag["set"]:
            raise KeyboardInterrupt
        flag["set"] = True
        sys.stderr.write("\nCtrl-C: stopping after the current step (press again to stop at once)\n")

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: flag["set"]
    finally:
        signal.signal(signal.SIGINT, previous)


def air_stage_on(opts: OptimiseOptions, scene) -> bool:
    """Whether the air stage runs: ``opts.air_stage`` when set, else whether ``scene`` has a group
    carried by one air (``[[group]] air = "shared"``)."""
    if opts.air_stage is not None:
        return bool(opts.air_stage)
    return any(getattr(g, "air", "own") == "shared" for g in getattr(scene, "groups", []))


def optimise(problem: OptimisationProblem, opts: OptimiseOptions | None = None, *,
             progress: Callable[[dict], None] | None = None, stop: Callable[[], bool] = lambda: False,
             resume: "SolverState | None" = None,
             on_iterate: Callable[[np.ndarray, np.ndarray, int], None] | None = None,
             on_state: Callable[["SolverState"], None] | None = None,
             style: Callable[[np.ndarray], float] | None = None) -> OptimiseResult:
    """Run the alternating optimisation (§5) from the plan, or from ``resume``: a
    :class:`~featherfall.spacetime.checkpoint.SolverState` taken by an earlier run of the same
    problem and options, from which this run goes on exactly as that run did (bit for bit).
    ``on_iterate(X, V, outer)`` sees every accepted iterate; ``on_state(state)`` sees the whole state at every boundary between stages (checkpoints; the
    result's ``state`` is the last one).  Ctrl-C (in the main thread) ends the run at the next
    check between steps and returns the last accepted iterate with ``interrupted`` set; a second
    Ctrl-C stops at once.  ``style`` (the
    objects' centres (frames, objects, 3) → a score, at most 1 within the style) turns on the
    style guard (:class:`StyleGuard`, ``opts.style_guard``).

    Each outer pass (module docstring): the force stage with the first object candidate, the
    remaining object candidates, then (if ``iterations`` > 0) the windows of frames in time
    order, each with the projected forward sweep and up to ``iterations`` projected L-BFGS (or
    gradient) steps; the passes end once converged (``tol``) or after ``outer``.  Every accepted
    step lowers E."""
    from .checkpoint import WINDOWS, SolverState
    from .constraints import PathInfluence

    opts = opts or OptimiseOptions()
    air_on = air_stage_on(opts, problem.scene)
    t0 = time.perf_counter()
    hard = problem.constraints
    if resume is None:
        X, V = hard.project(problem.X0.copy(), problem.V0.copy())
    else:  # the iterate as the run left it (projected then)
        X, V = resume.X.copy(), resume.V.copy()
    start_outer, start_phase = (0, 0) if resume is None else (resume.outer, resume.phase)
    F = len(X)
    guard = None
    if style is not None and opts.style_guard:
        guard = StyleGuard(style, problem, X, opts.style_guard_limit, restore=resume.guard if resume else None)
    influence = PathInfluence(problem.planned, opts.path_radius, opts.path_growth, opts.path_drop)
    pinned = {(b.object, b.frame) for b in hard.balls if b.kind == "position"}
    cost, terms, cerr = [], [], []
    vortices: list[SpacetimeVortex] = []
    last_fits: dict = {}  # the vortex stage's fits by stretch: the next pass's warm starts
    state = {"n": 0, "outer": start_outer}
    counters = {"rollouts": 0, "rejected": 0, "fields": 0, "objects": 0, "air": 0}
    air_log: list[dict] = []
    notes: list[str] = []
    interrupted = converged = False
    windows = _windows(F, opts.window)
    cache = max(b - a + 3 for a, b in windows)

    pass_starts: list[int] = []

    def record(e, parts, Xc, Vc, begin=False):
        if begin:
            pass_starts.append(len(cost))
        else:
            state["n"] += 1
        cost.append(float(e))
        terms.append({k: float(v) for k, v in parts.items()})
        err = max((v["excess"] for v in hard.violations(Xc, Vc)), default=0.0)
        cerr.append(err)
        if progress:
            progress({"iteration": state["n"], "outer": state["outer"], "cost": float(e), **parts,
                      "constraint_error": err})
        if on_iterate and not begin:
            on_iterate(Xc, Vc, state["outer"])

    obj: Objective | None = None
    totals: _Totals | None = None
    wind: WindGrid | None = None
    dt = problem.params.dt_frame

    base: dict = {}  # the object particles' predictions at the current X, V and field ({} if stale)

    def objective(vs, wd, ext=None, at=None):
        """The objective under vortices vs and wind wd at positions ``at`` (default X; ``ext``: their
        external_field there, if known)."""
        at = X if at is None else at
        o = Objective(problem, opts, ext if ext is not None else external_field(vs, at, dt, wd), cache_frames=cache)
        o.refresh_neighbours(at, keep=cache + 4 * opts.w + 2)
        o.built_at = at.copy()  # a checkpoint's record of where its field and neighbour sets were taken
        return o

    def full(o, Xs, Vs):
        """E over all frames under objective o at Xs, Vs (forward SPH only): (E, terms, the object
        predictions, every particle's predicted velocity)."""
        keep: dict = {}
        pv = np.zeros_like(Vs)
        e, _, _, parts = o.window(Xs, Vs, 0, F - 1).evaluate(Xs, Vs, grad=False, keep=keep, velocities=pv)
        return e, parts, keep, pv

    def fresh(vs, wd, ext=None):
        o = objective(vs, wd, ext)
        e, parts, o.kept, o.predicted_v = full(o, X, V)
        return o, (_Totals(o, parts) if np.isfinite(e) else None)

    trust = {"x": opts.object_trust}  # the object stage's trust region on centres, kept across passes
    ratio_v = opts.object_trust_velocity / opts.object_trust

    def candidate(o, cs, spatial, external_base=SAME_FIELD):
        """One Gauss–Newton candidate on the objects' paths from ``base`` (the predictions at X, V),
        evaluated exactly under objective o; the trust region follows it (docs/design.md): twice as
        large after one that reached its bound and gained at least half of what its model
        predicted, half as large after one that gained less than a quarter of it or was refused.
        Returns (E, terms, candidate, object predictions, all velocities), or None if it was refused
        or its model gains less than ``object_min_gain`` (then it is not evaluated)."""
        tx = trust["x"]
        cand = object_step(problem, X, V, base, o.external, o.w, opts.c32, opts.w, hard, cs,
                           trust_x=tx, trust_v=tx * ratio_v, iterations=opts.object_iterations,
                           spatial=spatial, c31=opts.c31, external_base=external_base,
                           step_acceleration=opts.object_step_acceleration)
        share = 1.0
        if guard is not None and not guard.allows(cand.X):
            # the style guard: the largest of STYLE_CUTS' shares of the step it allows (the
            # constraints are convex, so the shortened step still meets them; projected anyway)
            for share in STYLE_CUTS:
                Xs, Vs = cs.project(X + share * (cand.X - X), V + share * (cand.V - V))
                if guard.allows(Xs):
                    cand = replace(cand, X=Xs, V=Vs, max_move=share * cand.max_move)
                    guard.cut += 1
                    break
            else:
                guard.refused += 1
                trust["x"] = max(tx / 2, opts.object_trust / 16)
                return None
        # the model's gain along a share s of its step, were it quadratic with its minimum at the step
        modelled = (cand.model_before - cand.model_after) * share * (2.0 - share)
        if external_base is SAME_FIELD and modelled < opts.object_min_gain * totals.value:
            return None  # the model sees less than the least worthwhile gain: save the exact evaluation
        e, parts, keep, pv = full(o, cand.X, cand.V)
        if not (np.isfinite(e) and e < totals.value):
            trust["x"] = max(tx / 2, opts.object_trust / 16)
            return None
        rho = (totals.value - e) / modelled if modelled > 0 else 0.0
        if rho >= 0.5 and cand.max_move >= 0.9 * tx:
            trust["x"] = min(2 * tx, opts.object_trust_max)
        elif rho < 0.25:
            trust["x"] = max(tx / 2, opts.object_trust / 16)
        return e, parts, cand, keep, pv

    def accept(o, parts, cand, keep, pv):
        nonlocal totals, base
        X[:], V[:] = cand.X, cand.V
        totals, base = _Totals(o, parts), keep
        o.predicted_v = pv
        counters["objects"] += 1

    def spatial_of(o):
        # E_c's spatial part as each cluster sees it, from the velocities at the stage's start
        return spatial_targets(o.smooth.spatial, V, problem.members) if opts.c31 > 0 else None

    def current() -> bool:
        """E, its terms and the predictions at the current X, V under ``obj`` (after window steps,
        which leave them stale); False if the SPH prediction is not finite there."""
        nonlocal totals, base
        e0, p0, kept, pv = full(obj, X, V)
        if not np.isfinite(e0):
            base = {}
            return False
        totals, base, obj.predicted_v = _Totals(obj, p0), kept, pv
        return True

    def object_stage(cs, rounds):
        """Up to ``rounds`` Gauss–Newton candidates on the objects' paths (objectstep), each kept only
        if the exact E falls (X, V updated in place); a refused candidate ends the stage, since the
        next force stage changes the model."""
        nonlocal totals, base
        spatial = spatial_of(obj)
        for _ in range(rounds):
            if stop():
                return
            if not base and not current():
                return
            before = totals.value
            got = candidate(obj, cs, spatial)
            if got is None:
                return
            accept(obj, *got[1:])
            record(totals.value, totals.parts, X, V)
            if before - totals.value < opts.object_min_gain * totals.value:
                return  # the trust region or the path's balls hold the objects: the next would gain less

    def fit_field(needed, fits):
        """The force stage's field at the current X, V for the ``needed`` forces (vortices fitted along
        the vortex stretches, warm-started from ``fits`` and recording into it, then the wind to the
        rest; capped): (fitted vortices, [(vortices, wind)] — the chosen candidate or none —, the
        chosen candidate's field at X if known)."""
        fitted = fit_vortices(problem, X, V, opts, fits, forces=needed)
        if opts.select_vortices:
            rows = np.concatenate(problem.members) if problem.members else np.zeros(0, np.int64)
            fitted = select_vortices(fitted, needed[:, rows], X[:, rows], dt)
        candidates = []  # (vortices, wind): the vortices with the wind fitted to the rest
        if opts.wind:   # of the needed force, and the wind alone fitted to all of it
            vf = external_field(fitted, X, dt)
            system = WindSystem(X, dt, problem.scene.domain, nodes=opts.wind_nodes or wind_lattice_nodes(problem),
                                frames_per_node=opts.wind_frames_per_node, smoothness=opts.wind_smoothness)
            bound = opts.wind_bound
            if vf is not None and opts.vortices_first:
                # §5 gives the vortices priority: they stay, and the wind takes only what they leave
                rest = needed - np.stack(vf)
                del vf
                candidates.append((fitted, system.fit(rest, initial=wind, bound=bound)))
            else:
                if vf is not None:  # screened with a coarse solve, refined below if it is chosen
                    rest = needed - np.stack(vf)
                    del vf
                    candidates.append((fitted, system.fit(rest, initial=wind, rtol=SCREEN_RTOL, bound=bound)))
                candidates.append(([], system.fit(needed, initial=wind, bound=bound)))
        elif fitted:
            candidates.append((fitted, None))
        # the candidate that fits the needed forces best (the least first-order E_v left) is the
        # one evaluated; it replaces the field only if it lowers the exact E
        chosen = None  # the chosen candidate's field at X, kept for its objective
        if len(candidates) > 1:
            fields = [external_field(vs, X, dt, wd) for vs, wd in candidates]
            best = int(np.argmin([_misfit(needed, f) for f in fields]))
            chosen = fields[best]
            del fields
            if best == 0:
                candidates[0] = (fitted, system.fit(rest, initial=candidates[0][1], bound=opts.wind_bound))
                chosen = None  # refined: its field is computed again
            candidates = [candidates[best]]
        if opts.field_p99 is not None and candidates:
            vs, wd = candidates[0]
            # FIELD_MARGIN below the bound: the objects move after the field is fitted, and the
            # report measures it where they end (a 0.06 % rise on the gallery's maze)
            scaled = cap_field(problem, X, vs, wd, opts.field_p99 * (1.0 - FIELD_MARGIN))
            if scaled is not None:
                candidates = [scaled]
                chosen = None  # scaled: its field is computed again
        return fitted, candidates, chosen

    def needed_at(o):
        """The forces the motion needs beyond SPH and gravity (Eq. 9), from the predictions E was
        last evaluated with under objective o; zero where the ground or the hand holds an object."""
        if o.predicted_v is not None:
            needed = needed_forces(V, o.predicted_v, o.external, dt)
        else:
            needed = estimate_forces(X, V, problem.m, problem.kind, problem.params)
        for j in range(1, F):  # the ground, not the air, holds a resting object
            held = problem.held_particles(j)
            if held is not None:
                needed[j, held] = 0.0
        return needed

    def air_trial(k):
        """The air stage (spacetime.airstage): the gas set moving to carry the objects, kept with
        the field refitted to it only if E is then lower than at the current iterate."""
        nonlocal obj, totals, vortices, wind, base
        if obj.predicted_v is None and not current():
            return
        Xa, Va, info = air_candidate(problem, X, V, obj.predicted_v, obj.external, sigma=opts.air_sigma,
                                     sigma_t=opts.air_sigma_t, tau=opts.air_tau, steer_max=opts.air_steer_max)
        if not info["samples"]:
            return
        before = totals.value
        Xs, Vs = X.copy(), V.copy()
        X[:], V[:] = Xa, Va
        del Xa, Va
        obj.predictor.clear()
        kept, e_new = False, None
        o_a, t_a = fresh(vortices, wind)  # the candidate's predictions under the current field
        if t_a is not None and not stop():
            fits = dict(last_fits)
            _, cands, chosen = fit_field(needed_at(o_a), fits)
            o_a.predictor.clear()
            del o_a
            if cands:
                vs, wd = cands[0]
                o_n, t_n = fresh(vs, wd, chosen)
                e_new = t_n.value if t_n is not None else None
                if t_n is not None and t_n.value < before:
                    obj, totals, vortices, wind = o_n, t_n, vs, wd
                    base = obj.kept
                    last_fits.clear()
                    last_fits.update(fits)
                    counters["air"] += 1
                    counters["fields"] += 1
                    record(totals.value, totals.parts, X, V)
                    kept = True
                else:
                    o_n.predictor.clear()
        if not kept:
            X[:], V[:] = Xs, Vs
            notes.append(f"pass {k + 1}: the air stage's candidate did not lower E; the gas kept its motion")
        air_log.append({"pass": k + 1, **info, "E_before": before, "E_after": e_new, "kept": kept})

    last_state: list[SolverState] = []

    def take_state(k, phase, rounds=0):
        """The whole state at the boundary before stage ``phase`` of pass k (checkpoint.PHASES);
        none after a stage that a stop cut short."""
        if stop():
            return
        fresh_base = bool(base)
        st = SolverState(
            outer=k, phase=phase, rounds=rounds, X=X.copy(), V=V.copy(),
            field_at=None if obj is None else obj.built_at, vortices=list(vortices), wind=wind,
            totals=None if totals is None else dict(totals.parts), base_fresh=fresh_base,
            predicted_v=None if fresh_base or obj is None or obj.predicted_v is None else obj.predicted_v.copy(),
            trust=float(trust["x"]), fits=dict(last_fits), guard=guard.state() if guard is not None else None,
            rejected=0 if obj is None else int(obj.rejected),
            history={"cost": list(cost), "terms": [dict(t) for t in terms], "cerr": list(cerr),
                     "pass_starts": list(pass_starts), "n": state["n"], "counters": dict(counters),
                     "notes": list(notes), "air": [dict(a) for a in air_log]})
        last_state[:] = [st]
        if on_state is not None:
            on_state(st)

    if resume is not None:
        # the run that took the state, rebuilt: its objective at the positions it was built at (its
        # external field and neighbour sets), E's terms as it kept them, its predictions at X, V
        vortices, wind, trust["x"] = list(resume.vortices), resume.wind, resume.trust
        last_fits.update(resume.fits)
        h = resume.history
        cost[:], terms[:], cerr[:], pass_starts[:] = h["cost"], h["terms"], h["cerr"], h["pass_starts"]
        state["n"] = int(h["n"])
        counters.update(h["counters"])
        notes[:], air_log[:] = h["notes"], h["air"]
        if resume.field_at is not None:
            obj = objective(vortices, wind, at=resume.field_at)
            obj.rejected = resume.rejected
            totals = _Totals(obj, resume.totals)
            if resume.base_fresh:
                _, _, base, obj.predicted_v = full(obj, X, V)
            else:
                obj.predicted_v = resume.predicted_v

    ctrl_c = _deferred_ctrl_c()  # a Ctrl-C stops at the next check, with X, V consistent
    pressed, user_stop = ctrl_c.__enter__(), stop

    def stop():  # the stages' closures see this one
        return pressed() or user_stop()

    try:
        for k in range(start_outer, opts.outer):
            state["outer"] = k
            phase = start_phase if k == start_outer else 0
            if phase == 0:
                take_state(k, 0)
                if obj is not None:
                    counters["rejected"] += obj.rejected
                    obj.rejected = 0
                if totals is None:
                    obj, totals = fresh(vortices, wind)
                    if totals is None:
                        raise FloatingPointError("the SPH prediction of the starting motion is not finite")
                    base = obj.kept
                record(totals.value, totals.parts, X, V, begin=True)  # the pass's start
                if air_on and k >= AIR_FROM_PASS and problem.n_gas and not stop():
                    air_trial(k)
                take_state(k, 1)
            balls = influence.balls(k, skip=pinned)
            cs = ConstraintSet(balls + hard.balls, hard.members, hard.weights)
            rounds = opts.object_rounds if phase <= 1 else resume.rounds
            if phase <= 1:
                # force stage (the field's parameters are variables of S too): vortices fitted along
                # the vortex stretches, then the wind field to the rest of the needed force; they
                # replace the previous field only if they lower E at the current motion, and count
                # as an iteration when they do
                fitted, candidates, chosen = fit_field(needed_at(obj), last_fits)
                if candidates and not stop():
                    vs, wd = candidates[0]
                    obj.predictor.clear()  # one objective's kept forward passes at a time
                    joint = None
                    if rounds > 0 and base:
                        # the refitted field together with the first object candidate, its predictions
                        # corrected for the field's change by the object model: one exact evaluation
                        # for both (docs/design.md); if E does not fall, the field is tried alone
                        o_new, kept_trust = objective(vs, wd, chosen), trust["x"]
                        joint = candidate(o_new, cs, spatial_of(o_new), external_base=obj.external)
                        if joint is None:
                            trust["x"] = kept_trust  # the refusal may be the field's: the trust region stays
                    if joint is not None:
                        obj, vortices, wind = o_new, vs, wd
                        accept(obj, *joint[1:])
                        counters["fields"] += 1
                        rounds -= 1
                        record(totals.value, totals.parts, X, V)
                    else:
                        o_new, t_new = fresh(vs, wd, chosen)
                        o_new.predictor.clear()
                        if t_new is not None and t_new.value < totals.value:
                            obj, totals, vortices, wind = o_new, t_new, vs, wd
                            base = obj.kept
                            counters["fields"] += 1
                            record(totals.value, totals.parts, X, V)
                        else:
                            notes.append(f"pass {k + 1}: no refitted force field ({len(fitted)} vortices fitted) "
                                         f"lowered E; kept the previous")
                    del o_new, chosen
                take_state(k, 2, rounds)
            if phase <= 2:
                if rounds > 0:
                    object_stage(cs, rounds)
                take_state(k, 3)
            for w, (a, b) in enumerate(windows if opts.iterations > 0 else ()):  # off by default
                if WINDOWS + w < phase:
                    continue  # done before the state this run resumed from
                if stop():
                    break
                _window_stage(obj, cs, X, V, a, b, opts, opts.iterations, totals, record, stop, counters, guard)
                base, obj.predicted_v = {}, None
                take_state(k, WINDOWS + w + 1)
            if stop():
                interrupted = True
                break
            start_e = cost[pass_starts[-1]]
            if not balls and start_e - totals.value < opts.tol * start_e:
                converged = True  # the last pass under the final constraints gained less than tol
                break
    except KeyboardInterrupt:
        interrupted = True
    except SystemError as exc:  # a second Ctrl-C inside a compiled kernel's helper
        if not _interrupt_in_chain(exc):
            raise
        interrupted = True
    finally:
        interrupted = interrupted or pressed()
        ctrl_c.__exit__(None, None, None)
    if obj is not None:
        counters["rejected"] += obj.rejected
    X, V = hard.project(X, V)
    return OptimiseResult(X, V, cost, terms, cerr, vortices, time.perf_counter() - t0, state["n"], interrupted,
                          state["outer"], notes, rejected_steps=counters["rejected"], accepted_rollouts=counters["rollouts"],
                          pass_starts=pass_starts, wind=wind, accepted_fields=counters["fields"],
                          accepted_object_steps=counters["objects"], converged=converged,
                          style_guard=guard.report(X) if guard is not None else None,
                          accepted_air_steps=counters["air"], air=air_log,
                          state=last_state[0] if last_state else None)
