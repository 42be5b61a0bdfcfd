"""The spacetime solver (§5): minimise E = c1 E_x + c2 E_v + c3 E_c over all particle
positions and velocities, subject to the hard constraints, alternating with vortex fitting.

Outer passes (§5: "we alternate these two stages a few times"):
1. vortex stage — estimate the forces the current motion needs beyond SPH and gravity, fit the
   parametric spacetime vortex to them on every object stretch annotated ``vortex`` (at least
   ``min_vortex_frames`` frames), and fix the fitted vortices as the external field;
2. state stage — ``iterations`` steps of a projected method, with the planned path's influence
   as position balls of growing radius (dropped once large, §5), the hard constraints projected
   last so they always hold.

Two methods, both monotone (an iterate is accepted only if E decreases, so E never increases):
``pgd`` — projected gradient with Barzilai–Borwein steps and backtracking;
``lbfgs`` — projected L-BFGS: the two-loop direction from the last ``memory`` accepted steps,
backtracked along the projected path (scipy's L-BFGS-B takes box bounds only, not the balls
of the constraints, hence the hand-written two-loop recursion).
Variable subsets (§5: "only optimize a subset of the variables at a time"): with ``window``
set, each state stage sweeps disjoint windows of frames in turn, a few steps each.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..fields import ForceField, SpacetimeVortex
from .constraints import ConstraintSet
from .predictor import SPHPredictor
from .problem import OptimisationProblem
from .terms import SmoothnessTerm, dynamics_terms, spatial_mean_operator
from .vortexfit import estimate_forces, fit_vortex


@dataclass
class OptimiseOptions:
    c1: float = 1.0
    c2: float = 1.0
    c3: float = 0.1
    c31: float = 0.5
    c32: float = 0.5
    w: int = 3  # E_c temporal half-window, frames
    method: str = "pgd"
    outer: int = 3
    iterations: int = 10
    window: int | None = None
    memory: int = 8
    min_vortex_frames: int = 10
    max_backtracks: int = 30

    def __post_init__(self) -> None:
        if self.method not in ("pgd", "lbfgs"):
            raise ValueError(f"method {self.method!r}: expected 'pgd' or 'lbfgs'")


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


def neighbour_operators(X: np.ndarray, radius: float) -> list:
    """E_c's spatial averaging operator per frame: every particle within ``radius``."""
    ops = []
    n = X.shape[1]
    for f in range(X.shape[0]):
        pairs = cKDTree(X[f]).query_pairs(radius, output_type="ndarray")
        nb = [[] for _ in range(n)]
        for i, j in pairs:
            nb[i].append(j)
            nb[j].append(i)
        ops.append(spatial_mean_operator(nb, n))
    return ops


class Objective:
    """E and its gradient for the current external field and neighbour sets."""

    def __init__(self, problem: OptimisationProblem, opts: OptimiseOptions, external: list[np.ndarray] | None):
        self.p, self.o = problem, opts
        ext = (lambda j: external[j]) if external is not None else None
        self.predictor = SPHPredictor(problem.m, problem.kind, problem.params, external=ext)
        self.smooth: SmoothnessTerm | None = None

    def refresh_neighbours(self, X: np.ndarray) -> None:
        self.smooth = SmoothnessTerm(neighbour_operators(X, 2 * self.p.params.h), self.o.w, self.o.c31, self.o.c32)

    def __call__(self, X: np.ndarray, V: np.ndarray):
        ex, ev = dynamics_terms(X, V, self.predictor)
        ec = self.smooth(V)
        o = self.o
        e = o.c1 * ex.value + o.c2 * ev.value + o.c3 * ec.value
        gX = o.c1 * ex.grad_x + o.c2 * ev.grad_x
        gV = o.c1 * ex.grad_v + o.c2 * ev.grad_v + o.c3 * ec.grad_v
        if not np.isfinite(e) or not (np.all(np.isfinite(gX)) and np.all(np.isfinite(gV))):
            return np.inf, gX, gV, {"E_x": ex.value, "E_v": ev.value, "E_c": ec.value}
        return e, gX, gV, {"E_x": ex.value, "E_v": ev.value, "E_c": ec.value}


def _vortex_stretches(annotations: np.ndarray, min_len: int) -> list[tuple[int, int, int]]:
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
                 previous: list[SpacetimeVortex]) -> list[SpacetimeVortex]:
    """The vortex stage: one vortex per annotated stretch, fitted to the estimated forces on the
    object's centre along it (warm-started from the previous pass's vortex of that stretch)."""
    stretches = _vortex_stretches(problem.annotations, opts.min_vortex_frames)
    if not stretches:
        return []
    F = estimate_forces(X, V, problem.m, problem.kind, problem.params)
    dt = problem.params.dt_frame
    out = []
    for k, (o, a, b) in enumerate(stretches):
        idx, w = problem.members[o], problem.constraints.weights[o]
        frames = np.arange(max(a, 1), b + 1)
        pts = np.einsum("k,fkd->fd", w, X[frames][:, idx])
        force = np.einsum("k,fkd->fd", w, F[frames][:, idx])
        if len(frames) < 4 or not np.any(force):
            continue
        init = previous[k] if k < len(previous) else None
        try:
            out.append(fit_vortex(pts, frames * dt, force, init=init).vortex)
        except ValueError:
            continue
    return out


def external_field(vortices: list[SpacetimeVortex], X: np.ndarray, dt: float) -> list[np.ndarray] | None:
    """Per frame j, the vortices' acceleration at the particles' positions of frame j−1 (held
    fixed over the frame, as the predictor needs)."""
    if not vortices:
        return None
    field = ForceField(list(vortices), [])
    return [np.zeros_like(X[0])] + [field.evaluate(X[j - 1], (j - 1) * dt) for j in range(1, len(X))]


def _masked(cs: ConstraintSet, gX, gV, frames: slice | None):
    gX, gV = gX.copy(), gV.copy()
    cs.mask_gradient(gX, gV)
    if frames is not None:
        keep = np.zeros(len(gX), bool)
        keep[frames] = True
        gX[~keep] = 0.0
        gV[~keep] = 0.0
    return gX, gV


def _state_stage(obj: Objective, cs: ConstraintSet, X, V, opts: OptimiseOptions, steps: int, frames,
                 record: Callable, stop: Callable[[], bool]):
    """``steps`` monotone projected iterations on the variables of ``frames`` (all when None)."""
    e, gX, gV, parts = obj(X, V)
    gX, gV = _masked(cs, gX, gV, frames)
    alpha = 1.0 / max(float(np.sqrt(np.sum(gX ** 2) + np.sum(gV ** 2))), 1e-12) * 1e-2
    hist: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(steps):
        if stop():
            break
        g = np.concatenate([gX.ravel(), gV.ravel()])
        if opts.method == "lbfgs" and hist:
            q = g.copy()
            coeffs = []
            for s, y in reversed(hist):
                rho = 1.0 / float(y @ s)
                a = rho * float(s @ q)
                q -= a * y
                coeffs.append((rho, a, s, y))
            s, y = hist[-1]
            q *= float(s @ y) / float(y @ y)
            for rho, a, s, y in reversed(coeffs):
                q += (a - rho * float(y @ q)) * s
            d = -q
            if float(d @ g) >= 0:
                d, hist = -g, []
            step = 1.0
        else:
            d = -g
            step = alpha
        accepted = False
        first = True
        for _ in range(opts.max_backtracks):
            dX, dV = d[: X.size].reshape(X.shape), d[X.size:].reshape(V.shape)
            Xn, Vn = cs.project(X + step * dX, V + step * dV)
            en, gXn, gVn, pn = obj(Xn, Vn)
            if np.isfinite(en) and en < e:
                accepted = True
                break
            step *= 0.5
            first = False
        if not accepted:
            break  # no decrease along the projected path: converged for this stage
        gXn, gVn = _masked(cs, gXn, gVn, frames)
        gn = np.concatenate([gXn.ravel(), gVn.ravel()])
        s = np.concatenate([(Xn - X).ravel(), (Vn - V).ravel()])
        y = gn - g
        sy = float(s @ y)
        if sy > 1e-16 * float(s @ s):  # positive curvature: a Barzilai-Borwein step and an L-BFGS pair
            alpha = sy / float(y @ y)
            hist.append((s, y))
            hist = hist[-opts.memory:]
        elif d is not None and step == alpha:
            # negative curvature along the step (E is not convex): the step was accepted, so try
            # a longer one next time, or keep the shorter one the backtracking found
            alpha = alpha * 2.0 if first else step
        X, V, e, gX, gV, parts = Xn, Vn, en, gXn, gVn, pn
        record(e, parts, X, V)
    return X, V


def optimise(problem: OptimisationProblem, opts: OptimiseOptions | None = None, *,
             progress: Callable[[dict], None] | None = None, stop: Callable[[], bool] = lambda: False,
             start: tuple[np.ndarray, np.ndarray] | None = None, start_outer: int = 0,
             on_iterate: Callable[[np.ndarray, np.ndarray, int], None] | None = None) -> OptimiseResult:
    """Run the alternating optimisation (§5) from the plan (or ``start``, resuming at outer pass
    ``start_outer``).  ``on_iterate(X, V, outer)`` sees every accepted iterate (checkpoints);
    Ctrl-C returns the last accepted iterate with ``interrupted`` set."""
    from .constraints import PathInfluence

    opts = opts or OptimiseOptions()
    t0 = time.perf_counter()
    X, V = (problem.X0.copy(), problem.V0.copy()) if start is None else (start[0].copy(), start[1].copy())
    hard = problem.constraints
    X, V = hard.project(X, V)
    influence = PathInfluence(problem.planned)
    pinned = {(b.object, b.frame) for b in hard.balls if b.kind == "position"}
    cost, terms, cerr = [], [], []
    vortices: list[SpacetimeVortex] = []
    state = {"n": 0, "outer": start_outer}
    interrupted = False

    def record(e, parts, Xc, Vc):
        state["n"] += 1
        state["X"], state["V"] = Xc, Vc  # the latest accepted iterate is the best of its pass
        cost.append(float(e))
        terms.append({k: float(v) for k, v in parts.items()})
        err = max((v["excess"] for v in hard.violations(Xc, Vc)), default=0.0)
        cerr.append(err)
        if progress:
            progress({"iteration": state["n"], "cost": float(e), **parts, "constraint_error": err})
        if on_iterate:
            on_iterate(Xc, Vc, state["outer"])

    try:
        for k in range(start_outer, opts.outer):
            state["outer"] = k
            vortices = fit_vortices(problem, X, V, opts, vortices)
            obj = Objective(problem, opts, external_field(vortices, X, problem.params.dt_frame))
            obj.refresh_neighbours(X)
            balls = influence.balls(k, skip=pinned)
            cs = ConstraintSet(balls + hard.balls, hard.members, hard.weights)
            if not cost:
                e, _, _, parts = obj(X, V)
                record(e, parts, X, V)
            if opts.window:
                F = len(X)
                for a in range(0, F, opts.window):
                    X, V = _state_stage(obj, cs, X, V, opts, max(1, opts.iterations // max(1, F // opts.window)),
                                        slice(a, min(F, a + opts.window + 1)), record, stop)
            else:
                X, V = _state_stage(obj, cs, X, V, opts, opts.iterations, None, record, stop)
            if stop():
                interrupted = True
                break
    except KeyboardInterrupt:
        interrupted = True
        X, V = state.get("X", X), state.get("V", V)
    X, V = hard.project(X, V)
    return OptimiseResult(X, V, cost, terms, cerr, vortices, time.perf_counter() - t0, state["n"], interrupted,
                          state["outer"])
