"""Benchmark: one step of the featherfall grid gas simulator, optionally side by side with PhiFlow.

Prints one JSON line per case to stdout:

* ``featherfall_gas_step``            -- forces + vorticity confinement + semi-Lagrangian
                                          (RK2) self-advection + DCT projection, no obstacles
* ``featherfall_gas_step_maccormack`` -- the same with MacCormack advection
* ``featherfall_gas_step_obstacles``  -- semi-Lagrangian with a box and a cylinder (PCG path)
* ``phiflow_gas_step``                -- PhiFlow: force + ``advect.semi_lagrangian`` +
                                          ``fluid.make_incompressible`` (CG), float64
* ``ratio``                           -- PhiFlow median / featherfall median
* ``advection_vs_floor``              -- the semi-Lagrangian self-advection alone against its
                                          floor (one trilinear gather per face of each component),
                                          interleaved in one run

Every case starts from the same smooth random velocity and applies the same
vortex-like force.  The first step (JIT compilation or tracing) is excluded
from the timing.  ``divergence_rel`` is max|div u| * dx / max|u| after the
last step, computed here by the same numpy MAC formula for both codes.

Usage: python benchmarks/gas_step.py --res 64 --steps 20 [--no-peer]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

L_BOX = 4.0
DT = 1.0 / 30.0


def modes(seed=0, count=6):
    rng = np.random.default_rng(seed)
    k = rng.uniform(0.4, 1.6, size=(count, 3, 3))       # (mode, component, axis) wavenumbers, 1/m
    ph = rng.uniform(0, 2 * np.pi, size=(count, 3, 3))
    amp = rng.normal(0, 0.6, size=(count, 3))
    return k, ph, amp


def initial_velocity_np(points, seed=0):
    """Smooth random field (products of sines), m/s."""
    k, ph, amp = modes(seed)
    out = np.zeros_like(points)
    for m in range(k.shape[0]):
        for c in range(3):
            term = amp[m, c]
            for a in range(3):
                term = term * np.sin(k[m, c, a] * points[:, a] + ph[m, c, a])
            out[:, c] += term
    return out


def vortex_force_np(points):
    """A ring-free vortex force about the z axis through the box centre, m/s^2."""
    r = points - 0.5 * L_BOX
    s = 4.0 * np.exp(-(r[:, 0] ** 2 + r[:, 1] ** 2) / 0.8)
    return np.stack([-r[:, 1] * s, r[:, 0] * s, 0.5 * np.ones(len(points)) * s], 1)


def divergence_rel(u, v, w, dx):
    d = (np.diff(u, axis=0) + np.diff(v, axis=1) + np.diff(w, axis=2)) / dx
    vmax = max(np.abs(u).max(), np.abs(v).max(), np.abs(w).max())
    return float(np.abs(d).max() * dx / vmax)


def env_info():
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu": cpu, "python": platform.python_version(),
            "loadavg_1min": round(os.getloadavg()[0], 2)}


def bench_featherfall(res, steps, advection="semi-lagrangian", obstacles=False):
    from featherfall.gas import GasSimulator, GridSpec

    g = GridSpec((res,) * 3, (0.0, 0.0, 0.0), (L_BOX,) * 3)
    solid = None
    if obstacles:
        c = g.cell_centres()
        solid = ((np.abs(c[..., 0] - 2.6) < 0.4) & (np.abs(c[..., 1] - 1.4) < 0.3)
                 & (np.abs(c[..., 2] - 2.0) < 0.6))
        solid |= (c[..., 0] - 1.1) ** 2 + (c[..., 2] - 2.8) ** 2 < 0.3 ** 2
    sim = GasSimulator(g, dt=DT, solid=solid, advection=advection, confinement=0.3)
    sim.set_velocity_from_function(initial_velocity_np)
    force = np.ascontiguousarray(vortex_force_np(g.cell_centres().reshape(-1, 3)).reshape(g.res + (3,)))
    sim.step(force)                                  # JIT warm-up, not timed
    times, parts, iters = [], {"forces": [], "advect": [], "project": []}, []
    for _ in range(steps):
        t0 = time.perf_counter()
        sim.step(force)
        times.append(time.perf_counter() - t0)
        for key in parts:
            parts[key].append(sim.last_timings[key])
        iters.append(sim.last_projection["iterations"])
    name = "featherfall_gas_step"
    if advection != "semi-lagrangian":
        name += "_" + advection
    if obstacles:
        name += "_obstacles"
    out = {
        "case": name, "res": res, "steps": steps, "advection": advection,
        "seconds_median": statistics.median(times), "seconds_min": min(times),
        "divergence_rel": divergence_rel(sim.u, sim.v, sim.w, g.dx),
        "breakdown_ms_median": {k: round(1e3 * statistics.median(v), 3) for k, v in parts.items()},
        "pressure": sim.last_projection["method"],
    }
    if obstacles:
        out["pcg_iterations"] = iters
    return out


def _floor_kernel():
    """The advection floor: each MAC component gathered once per face (trilinear, the same
    ``interp_flat`` the advection uses, branch-free and vectorised like it) at the face moved by a
    fixed fraction of a cell, written to ``out``: the loads and interpolation any semi-Lagrangian
    step needs, nothing else.  An RK2 trace needs at least four such gathers per face (the three
    velocity components at the midpoint, then the component itself)."""
    from numba import njit, prange

    from featherfall.gas.interp import interp_flat

    @njit(parallel=True, cache=False)
    def gather(q, out, dx, dy, dz):
        n0, n1, n2 = q.shape
        qf = q.reshape(-1)
        for i in prange(n0):
            for j in range(n1):
                for k in range(n2):
                    out[i, j, k] = interp_flat(qf, n0, n1, n2, i - dx, j - dy, k - dz)

    return gather


def _issue_floor_kernel():
    """The issue's floor ("a trilinear gather of u, v, w and a scalar"): per face of a component,
    the velocity (u, v, w, each gathered trilinearly) at the face moved by a fixed fraction of a
    cell and the component itself gathered there -- what a semi-Lagrangian step with a
    first-order trace loads and interpolates; the velocity enters the result (times 0) so that
    it is not optimised away."""
    from numba import njit, prange

    from featherfall.gas.interp import interp_flat, velocity_flat

    @njit(parallel=True, cache=False)
    def gather(q, u, v, w, ox, oy, oz, out, dx, dy, dz):
        n0, n1, n2 = q.shape
        nx, ny, nz = u.shape[0] - 1, v.shape[1] - 1, w.shape[2] - 1
        qf, uf, vf, wf = q.reshape(-1), u.reshape(-1), v.reshape(-1), w.reshape(-1)
        for i in prange(n0):
            for j in range(n1):
                for k in range(n2):
                    a, b, c = velocity_flat(uf, vf, wf, nx, ny, nz, i + ox - dx, j + oy - dy, k + oz - dz)
                    out[i, j, k] = interp_flat(qf, n0, n1, n2, i - dx, j - dy, k - dz) + 0.0 * (a + b + c)

    return gather


def bench_advection_floor(res, steps):
    """Semi-Lagrangian self-advection (RK2) of a 64^3 field against its floor, in one run."""
    from featherfall.gas import GasSimulator, GridSpec
    from featherfall.gas.advect import AdvectionWorkspace, advect_velocity

    g = GridSpec((res,) * 3, (0.0, 0.0, 0.0), (L_BOX,) * 3)
    sim = GasSimulator(g, dt=DT, advection="semi-lagrangian", confinement=0.3)
    sim.set_velocity_from_function(initial_velocity_np)
    u, v, w = sim.u, sim.v, sim.w
    outs = [np.zeros_like(a) for a in (u, v, w)]
    work = AdvectionWorkspace([a.shape for a in (u, v, w)], "semi-lagrangian")
    gather = _floor_kernel()
    gather_issue = _issue_floor_kernel()
    offsets = ((0.0, 0.5, 0.5), (0.5, 0.0, 0.5), (0.5, 0.5, 0.0))

    def adv():
        advect_velocity(u, v, w, DT, g.dx, outs, work)

    def floor():
        for a, o in zip((u, v, w), outs):
            gather(a, o, 0.37, 0.21, 0.13)

    def floor_issue():
        for a, o, off in zip((u, v, w), outs, offsets):
            gather_issue(a, u, v, w, *off, o, 0.37, 0.21, 0.13)

    adv()
    floor()  # compile and warm
    floor_issue()
    t_adv, t_floor, t_issue = [], [], []
    for _ in range(steps):  # interleaved, so that all see the same machine
        t = time.perf_counter()
        adv()
        t_adv.append(time.perf_counter() - t)
        t = time.perf_counter()
        floor()
        t_floor.append(time.perf_counter() - t)
        t = time.perf_counter()
        floor_issue()
        t_issue.append(time.perf_counter() - t)
    a, f, fi = statistics.median(t_adv), statistics.median(t_floor), statistics.median(t_issue)
    return {"case": "advection_vs_floor", "res": res, "steps": steps, "advection_seconds_median": a,
            "floor_seconds_median": f, "ratio_to_floor": a / f,
            "floor": "one trilinear gather per face of each component (u, v, w)",
            "issue_floor_seconds_median": fi, "ratio_to_issue_floor": a / fi,
            "issue_floor": "per face: a trilinear gather of u, v, w and of the component (the issue's wording)"}


def bench_phiflow(res, steps, rel_tol, method="scipy-CG"):
    from phi.flow import Box, Solve, StaggeredGrid, advect, extrapolation, fluid, math, vec

    math.set_global_precision(64)
    k, ph, amp = modes(0)

    def init(pos):
        comps = []
        for c in range(3):
            tot = 0.0
            for m in range(k.shape[0]):
                term = float(amp[m, c])
                for a, ax in enumerate("xyz"):
                    term = term * math.sin(float(k[m, c, a]) * pos.vector[ax] + float(ph[m, c, a]))
                tot = tot + term
            comps.append(tot)
        return vec(x=comps[0], y=comps[1], z=comps[2])

    def force_fn(pos):
        rx = pos.vector["x"] - 0.5 * L_BOX
        ry = pos.vector["y"] - 0.5 * L_BOX
        s = 4.0 * math.exp(-(rx ** 2 + ry ** 2) / 0.8)
        return vec(x=-ry * s, y=rx * s, z=0.5 * s)

    bounds = Box(x=L_BOX, y=L_BOX, z=L_BOX)
    v = StaggeredGrid(init, extrapolation.ZERO, x=res, y=res, z=res, bounds=bounds)
    f = StaggeredGrid(force_fn, extrapolation.ZERO, x=res, y=res, z=res, bounds=bounds)
    # A closed box makes the pressure system singular (constants).  PhiFlow's own "CG"
    # raised Diverged after some steps at 64^3 in our runs; its SciPy-backed CG did not.
    solve = Solve(method, rel_tol, rel_tol, max_iterations=5000, rank_deficiency=1)

    def step(v):
        v = v + DT * f
        v = advect.semi_lagrangian(v, v, DT)
        v, _ = fluid.make_incompressible(v, (), solve)
        return v

    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # PhiFlow's rank-deficiency notice for closed boxes
        v = step(v)                                # warm-up, not timed
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            v = step(v)
            times.append(time.perf_counter() - t0)
    # interior faces only are stored for zero-flux walls; the wall faces are zero
    comps = []
    for a, ax in enumerate("xyz"):
        inner = v.vector[ax].values.numpy("x,y,z")
        pad = [(0, 0)] * 3
        pad[a] = (1, 1)
        comps.append(np.pad(inner, pad))
    import phi
    return {
        "case": "phiflow_gas_step", "res": res, "steps": steps, "advection": "semi-lagrangian (PhiFlow)",
        "seconds_median": statistics.median(times), "seconds_min": min(times),
        "divergence_rel": divergence_rel(*comps, L_BOX / res),
        "solver": f"{method} rel_tol=abs_tol={rel_tol:g}, float64, numpy backend",
        "phiflow_version": phi.__version__,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per case (after one warm-up)")
    ap.add_argument("--peer", dest="peer", action="store_true", default=True,
                    help="also run PhiFlow (default)")
    ap.add_argument("--no-peer", dest="peer", action="store_false", help="skip PhiFlow")
    ap.add_argument("--peer-steps", type=int, default=None, help="timed PhiFlow steps (default: --steps)")
    ap.add_argument("--peer-tol", type=float, default=1e-5, help="PhiFlow CG relative/absolute tolerance")
    ap.add_argument("--peer-solver", default="scipy-CG", help="PhiFlow Solve method name")
    ap.add_argument("--extra", action=argparse.BooleanOptionalAction, default=True,
                    help="also time MacCormack and the obstacle (PCG) case")
    args = ap.parse_args(argv)

    info = env_info()
    ours = bench_featherfall(args.res, args.steps)
    print(json.dumps({**ours, **info}), flush=True)
    print(json.dumps({**bench_advection_floor(args.res, args.steps), **info}), flush=True)
    if args.extra:
        print(json.dumps({**bench_featherfall(args.res, args.steps, "maccormack"), **info}), flush=True)
        print(json.dumps({**bench_featherfall(args.res, args.steps, obstacles=True), **info}), flush=True)
    if args.peer:
        try:
            peer = bench_phiflow(args.res, args.peer_steps or args.steps, args.peer_tol, args.peer_solver)
        except ImportError as exc:
            print(json.dumps({"case": "phiflow_gas_step", "res": args.res, "error": f"PhiFlow not importable: {exc}"}),
                  flush=True)
            return 0
        info = {**info, "loadavg_1min": round(os.getloadavg()[0], 2)}
        print(json.dumps({**peer, **info}), flush=True)
        print(json.dumps({"case": "ratio", "res": args.res,
                          "speedup_featherfall_vs_phiflow": peer["seconds_median"] / ours["seconds_median"],
                          "featherfall_seconds_median": ours["seconds_median"],
                          "phiflow_seconds_median": peer["seconds_median"],
                          "featherfall_divergence_rel": ours["divergence_rel"],
                          "phiflow_divergence_rel": peer["divergence_rel"]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
