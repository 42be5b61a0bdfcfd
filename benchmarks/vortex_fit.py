"""Benchmark: fit_vortex (Numba residual and analytic Jacobian) against the former path
(Python residual through SpacetimeVortex.evaluate, scipy's 2-point Jacobian), same start,
bounds and least_squares settings.

Stretches like the optimiser's: a vortex of strength 1-5 and core 0.2-0.4 m, 20-60 samples of
an object's centre along a curved path through it over ~1 s, forces with 5 % noise, fitted
within a 4 m domain from the data-driven initial guess.  Prints a table of median times.
"""

from __future__ import annotations

import statistics
import time

import numba
import numpy as np
from scipy.optimize import least_squares

from featherfall.fields import SpacetimeVortex
from featherfall.spacetime.vortexfit import _jacobian_nb, _model, _residual_nb, _start_and_bounds, fit_vortex

DOMAIN = ((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
MIN_CORE = 0.1


def stretch(rng, n):
    """A known vortex and n noisy samples of its force along a curved path over ~1 s."""
    c = rng.uniform(1.5, 2.5, 3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    half = rng.uniform(0.3, 0.8)
    t0 = rng.uniform(0.3, 0.7)
    v = SpacetimeVortex(tuple(c - half * axis), tuple(c + half * axis), rng.uniform(1, 5) * rng.choice([-1, 1]),
                        t0, rng.uniform(0.5, 1.5), rng.uniform(0.2, 0.4))
    t = np.linspace(0.0, 1.0, n)
    u = rng.normal(size=3)
    w = np.cross(u, axis)
    w /= np.linalg.norm(w)
    start = c + 0.3 * rng.normal(size=3) - 0.6 * w
    pts = start + np.outer(t, 1.2 * w) + np.outer(np.sin(np.pi * t), 0.3 * np.cross(axis, w))
    f = np.stack([v.evaluate(p[None], tt)[0] for p, tt in zip(pts, t)])
    f += 0.05 * np.sqrt(np.mean(np.sum(f ** 2, 1))) * rng.normal(size=f.shape) / np.sqrt(3)
    return pts, t, f


def fit_old(pts, t, f, max_nfev=400):
    """The former fit_vortex: Python residual, scipy's numerical Jacobian."""
    start, bounds = _start_and_bounds(pts, t, f, None, DOMAIN, MIN_CORE)
    res = least_squares(lambda th: (_model(th, pts, t) - f).ravel(), start, method="trf", max_nfev=max_nfev,
                        x_scale="jac", bounds=bounds)
    return float(np.sqrt(np.mean(res.fun ** 2) * 3))


def fit_new(pts, t, f):
    return fit_vortex(pts, t, f, domain=DOMAIN, min_core=MIN_CORE).rms_residual


def main(repeats: int = 7):
    rng = np.random.default_rng(0)
    cases = [stretch(rng, n) for n in (20, 30, 40, 50, 60)]
    fit_old(*cases[0])
    fit_new(*cases[0])  # compile / warm
    print(f"{'n':>4} {'old ms':>9} {'new ms':>9} {'ratio':>7} {'rel resid old':>14} {'rel resid new':>14}")
    tot_old = tot_new = 0.0
    for pts, t, f in cases:
        times = {}
        rr = {}
        for name, fn in (("old", fit_old), ("new", fit_new)):
            ts = []
            for _ in range(repeats):
                t1 = time.perf_counter()
                r = fn(pts, t, f)
                ts.append(time.perf_counter() - t1)
            times[name] = statistics.median(ts)
            rr[name] = r / np.sqrt(np.mean(np.sum(f ** 2, 1)))
        tot_old += times["old"]
        tot_new += times["new"]
        print(f"{len(t):4d} {1e3 * times['old']:9.2f} {1e3 * times['new']:9.2f} {times['old'] / times['new']:7.1f}"
              f" {rr['old']:14.8f} {rr['new']:14.8f}")
    print(f" all {1e3 * tot_old:9.2f} {1e3 * tot_new:9.2f} {tot_old / tot_new:7.1f}")
    pts, t, f = cases[-1]
    theta, _ = _start_and_bounds(pts, t, f, None, DOMAIN, MIN_CORE)
    one = {"python model": lambda: _model(theta, pts, t), "numba residual": lambda: _residual_nb(theta, pts, t, f),
           "numba jacobian": lambda: _jacobian_nb(theta, pts, t)}
    for name, fn in one.items():
        k = 2000
        t1 = time.perf_counter()
        for _ in range(k):
            fn()
        print(f"one {name} call, n = {len(t)}: {1e6 * (time.perf_counter() - t1) / k:.1f} us")
    print(f"numba threads: {numba.get_num_threads()}")


if __name__ == "__main__":
    main()
