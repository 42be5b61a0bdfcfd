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


def _random_thetas(rng, k):
    """Packed parameters: centres near the origin, any axis, half-length 0.2-2 m, strength of
    either sign, durations 0.3-3 s, cores 0.1-0.6 m."""
    out = []
    for _ in range(k):
        out.append(np.concatenate([rng.normal(scale=0.3, size=3), rng.uniform(-np.pi, np.pi, 1),
                                   rng.uniform(-1.5, 1.5, 1), rng.uniform(np.log(0.2), np.log(2.0), 1),
                                   rng.uniform(1, 5, 1) * rng.choice([-1, 1]), rng.uniform(0, 1, 1),
                                   rng.uniform(np.log(0.3), np.log(3.0), 1),
                                   rng.uniform(np.log(0.1), np.log(0.6), 1)]))
    return out


def test_numba_residual_matches_the_python_model():
    from featherfall.spacetime.vortexfit import _model, _residual_nb, _unpack

    rng = np.random.default_rng(3)
    for theta in _random_thetas(rng, 8):
        pts = rng.normal(scale=0.8, size=(40, 3))
        pts[0] = _unpack(theta).p1  # on a pole: the kernel's guard gives no force there
        t = rng.uniform(-0.5, 1.5, 40)
        f = rng.normal(size=(40, 3))
        want = (_model(theta, pts, t) - f).ravel()
        got = _residual_nb(theta, pts, t, f)
        assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()
        zero = theta.copy()
        zero[6] = 0.0
        np.testing.assert_array_equal(_residual_nb(zero, pts, t, f), -f.ravel())


def test_analytic_jacobian_matches_central_differences():
    from featherfall.spacetime.vortexfit import _jacobian_nb, _residual_nb

    rng = np.random.default_rng(4)
    for theta in _random_thetas(rng, 8):
        pts = rng.normal(scale=0.8, size=(30, 3))
        t = rng.uniform(-0.5, 1.5, 30)
        f = np.zeros((30, 3))
        J = _jacobian_nb(theta, pts, t)
        assert J.shape == (90, 10)
        for k in range(10):
            h = 1e-5 * max(1.0, abs(theta[k]))
            e = np.zeros(10)
            e[k] = h
            fd = (_residual_nb(theta + e, pts, t, f) - _residual_nb(theta - e, pts, t, f)) / (2 * h)
            scale = np.abs(fd).max() + 1e-12
            assert np.abs(J[:, k] - fd).max() <= 1e-6 * scale, k


def _stretch(rng, n=40):
    """A known vortex and its forces, with 5 % noise, on an object's curved path over 1 s."""
    c = np.array([2.0, 2.1, 1.9])
    axis = np.array([0.3, 0.9, -0.3]) / np.linalg.norm([0.3, 0.9, -0.3])
    v = SpacetimeVortex(tuple(c - 0.5 * axis), tuple(c + 0.5 * axis), 2.5, 0.45, 0.9, 0.3)
    t = np.linspace(0.0, 1.0, n)
    w = np.cross(axis, [1.0, 0.0, 0.0])
    w /= np.linalg.norm(w)
    pts = c - 0.6 * w + np.outer(t, 1.2 * w) + np.outer(np.sin(np.pi * t), 0.3 * np.cross(axis, w))
    f = np.stack([v.evaluate(p[None], tt)[0] for p, tt in zip(pts, t)])
    f += 0.05 * np.sqrt(np.mean(np.sum(f ** 2, 1))) * rng.normal(size=f.shape) / np.sqrt(3)
    return pts, t, f


def test_fit_matches_the_python_residual_with_a_numerical_jacobian():
    """The Numba residual with the analytic Jacobian reaches the fit that the Python model with
    scipy's 2-point Jacobian reaches, from the same start within the same bounds."""
    from scipy.optimize import least_squares

    from featherfall.spacetime.vortexfit import _model, _start_and_bounds, _unpack

    domain = ((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    for seed, n in ((5, 25), (6, 40), (7, 60)):
        pts, t, f = _stretch(np.random.default_rng(seed), n)
        start, bounds = _start_and_bounds(pts, t, f, None, domain, 0.1)
        old = least_squares(lambda th: (_model(th, pts, t) - f).ravel(), start, method="trf", max_nfev=400,
                            x_scale="jac", bounds=bounds)
        fit = fit_vortex(pts, t, f, domain=domain, min_core=0.1)
        assert fit.success
        old_rel = float(np.sqrt(np.mean(old.fun ** 2) * 3)) / fit.rms_force
        assert abs(fit.relative_residual - old_rel) < 1e-6
        ov, v = _unpack(old.x), fit.vortex
        assert abs(abs(float(np.dot(v.axis, ov.axis))) - 1) < 1e-4
        assert np.linalg.norm(v.centre - ov.centre) < 1e-3
        for tt in (0.25, 0.5, 0.75):
            np.testing.assert_allclose(v.evaluate(pts, tt), ov.evaluate(pts, tt), atol=1e-3 * fit.rms_force)
