"""Fitting the spacetime vortex (App. C) to sampled forces recovers a known vortex."""

import numpy as np
import pytest

from featherfall.fields import SpacetimeVortex
from featherfall.spacetime.vortexfit import fit_vortex, initial_guess

TRUE = SpacetimeVortex((1.6, 1.2, 2.0), (2.2, 2.4, 2.1), strength=3.0, t0=4.0, duration=5.0, core_radius=0.25)


def samples(rng, n=120, noise=0.0):
    """Points on a few trajectory-like stretches around the vortex, at times spread over 6 s."""
    c = TRUE.centre
    pts = c + rng.normal(scale=0.5, size=(n, 3))
    t = rng.uniform(1.0, 7.0, n)
    f = np.stack([TRUE.evaluate(p[None], tt)[0] for p, tt in zip(pts, t)])
    f += noise * np.sqrt(np.mean(np.sum(f ** 2, 1))) * rng.normal(size=f.shape) / np.sqrt(3)
    return pts, t, f


def test_noise_free_samples_are_reproduced_and_the_vortex_recovered():
    rng = np.random.default_rng(0)
    pts, t, f = samples(rng)
    fit = fit_vortex(pts, t, f)
    assert fit.success
    assert fit.relative_residual < 1e-4
    v = fit.vortex
    # the pole order and the sign of the axis are a symmetry of Eq. 13 (swapping p1 and p2
    # flips the circulation together with the axis), so compare sign-free quantities
    assert abs(abs(float(np.dot(v.axis, TRUE.axis))) - 1) < 1e-4
    assert np.linalg.norm(v.centre - TRUE.centre) < 1e-3
    assert v.t0 == pytest.approx(TRUE.t0, abs=1e-3)
    assert v.duration == pytest.approx(TRUE.duration, rel=1e-3)
    assert v.core_radius == pytest.approx(TRUE.core_radius, rel=1e-2)
    # the field itself at new points and times
    q = TRUE.centre + rng.normal(scale=0.5, size=(50, 3))
    for p in q[:10]:
        np.testing.assert_allclose(v.evaluate(p[None], 3.0), TRUE.evaluate(p[None], 3.0), rtol=1e-3, atol=1e-5)


def test_noisy_samples_fit_to_the_noise_level():
    rng = np.random.default_rng(1)
    pts, t, f = samples(rng, n=200, noise=0.05)
    fit = fit_vortex(pts, t, f)
    assert fit.relative_residual < 0.08  # the noise is 5 % of the RMS force
    assert abs(abs(float(np.dot(fit.vortex.axis, TRUE.axis))) - 1) < 0.02


def test_initial_guess_points_the_axis_across_the_forces():
    rng = np.random.default_rng(2)
    pts, t, f = samples(rng)
    g = initial_guess(pts, t, f)
    assert abs(float(np.dot(g.axis, TRUE.axis))) > 0.9
    assert np.linalg.norm(g.centre - TRUE.centre) < 0.5


def test_bad_input():
    with pytest.raises(ValueError, match="at least 4"):
        fit_vortex(np.zeros((3, 3)), np.zeros(3), np.ones((3, 3)))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        fit_vortex(np.zeros((5, 2)), np.zeros(5), np.ones((5, 2)))


def _simulate(ext_fn, frames=3):
    from featherfall.sph import SPHParams, frame_step, make_gas_block

    gas = make_gas_block((0, 0, 0), (1.2, 1.2, 1.2), 0.3, 1.2)
    p = SPHParams.for_spacing(0.3)
    X, V = [gas.x.copy()], [np.zeros_like(gas.x)]
    for _ in range(frames):
        x, v = frame_step(X[-1], V[-1], gas.m, gas.kind, p, external=ext_fn(X[-1]))
        X.append(x)
        V.append(v)
    return np.array(X), np.array(V), gas, p


def test_forces_estimated_from_a_simulated_sequence():
    """A uniform external field is recovered exactly: SPH forces depend only on relative
    positions and velocities (Galilean invariance), so the field adds Δt·F to every velocity."""
    from featherfall.spacetime.vortexfit import estimate_forces

    e = np.array([0.4, -0.2, 0.3])
    X, V, gas, p = _simulate(lambda x: np.tile(e, (len(x), 1)))
    F = estimate_forces(X, V, gas.m, gas.kind, p)
    assert np.all(F[0] == 0)
    np.testing.assert_allclose(F[1:], np.broadcast_to(e, F[1:].shape), atol=1e-8)


def test_forces_estimated_for_a_swirling_field():
    """A non-uniform field is recovered only to first order: within one frame the gas's pressure and
    viscosity already respond to the motion the field drives.  Stated bound for a solid-body swirl
    of a free 1.2 m block: 35 % of the field's size (measured 27 %)."""
    from featherfall.spacetime.vortexfit import estimate_forces

    omega = np.array([0.0, 1.0, 0.0])
    swirl = lambda x: np.cross(omega, x - 0.6)
    X, V, gas, p = _simulate(swirl)
    F = estimate_forces(X, V, gas.m, gas.kind, p)
    want = np.stack([swirl(x) for x in X[:-1]])
    err = np.abs(F[1:] - want).max() / np.abs(want).max()
    assert err < 0.35, err


def test_bounded_fit_recovers_the_vortex_and_keeps_an_ill_posed_fit_physical():
    from featherfall.spacetime.vortexfit import fit_bounds

    rng = np.random.default_rng(0)
    pts, t, f = samples(rng)
    domain = ((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    fit = fit_vortex(pts, t, f, domain=domain, min_core=0.1)
    assert fit.relative_residual < 1e-3
    assert np.linalg.norm(fit.vortex.centre - TRUE.centre) < 1e-2
    # a uniform upward force along one stretch: no vortex explains it; the fit stays in bounds
    line = np.stack([np.linspace(1, 3, 40), np.full(40, 2.0), np.full(40, 2.0)], 1)
    tt = np.linspace(0, 2, 40)
    up = np.tile([0.0, 9.0, 0.0], (40, 1))
    fit = fit_vortex(line, tt, up, domain=domain, min_core=0.37)
    lo, hi = fit_bounds(line, tt, up, domain, 0.37)
    v = fit.vortex
    assert np.all(v.centre >= lo[:3] - 1e-9) and np.all(v.centre <= hi[:3] + 1e-9)
    assert 0.37 - 1e-9 <= v.core_radius <= 2.0 + 1e-9
    assert abs(v.strength) <= hi[6] + 1e-9
    assert 0.5 * np.linalg.norm(np.subtract(v.p2, v.p1)) <= np.exp(hi[5]) + 1e-9
