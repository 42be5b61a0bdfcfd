"""The planner's curve tools against SciPy's (the reference they replace at start-up) and
against cases known by hand."""

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

from featherfall.motion.curves import gaussian_kernel, gaussian_smooth, spline_resample


@pytest.mark.parametrize("p", [2, 3, 4, 5, 6, 9, 40, 301])
def test_spline_equals_scipys_not_a_knot_spline(p):
    rng = np.random.default_rng(p)
    y = np.cumsum(rng.normal(size=(p, 3)), axis=0)
    u = np.concatenate([np.linspace(0, p - 1, 123), [-0.3, p - 0.6]])  # and a little outside
    want = CubicSpline(np.arange(p), y, axis=0)(u)
    np.testing.assert_allclose(spline_resample(y, u), want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_spline_reproduces_a_cubic_and_passes_through_its_knots():
    t = np.arange(7.0)
    cubic = 0.3 * t ** 3 - t ** 2 + 2.0 * t - 1.0
    u = np.linspace(0, 6, 50)
    np.testing.assert_allclose(spline_resample(cubic, u), 0.3 * u ** 3 - u ** 2 + 2.0 * u - 1.0, atol=1e-12)
    np.testing.assert_allclose(spline_resample(cubic, t), cubic, atol=1e-12)
    assert spline_resample(np.array([[1.0, 2.0, 3.0]]), np.array([0.0, 2.0])).shape == (2, 3)


@pytest.mark.parametrize("sigma", [0.4, 1.0, 2.0, 2.7, 6.0])
def test_gaussian_smooth_equals_scipys_with_held_ends(sigma):
    x = np.random.default_rng(3).normal(size=(60, 2))
    np.testing.assert_allclose(gaussian_smooth(x, sigma, axis=0),
                               gaussian_filter1d(x, sigma, axis=0, mode="nearest"), rtol=0, atol=1e-14)
    np.testing.assert_allclose(gaussian_smooth(x.T, sigma, axis=1),
                               gaussian_filter1d(x.T, sigma, axis=1, mode="nearest"), rtol=0, atol=1e-14)


def test_gaussian_smooth_keeps_lines_and_constants_and_its_kernel_is_a_unit_gaussian():
    line = np.linspace(-2, 5, 80)
    inner = slice(20, 60)  # far from the held ends, a symmetric kernel leaves a line alone
    np.testing.assert_allclose(gaussian_smooth(line, 3.0)[inner], line[inner], atol=1e-12)
    np.testing.assert_allclose(gaussian_smooth(np.full(10, 4.0), 2.0), 4.0, rtol=1e-15)
    w = gaussian_kernel(2.0)
    assert len(w) == 17 and w.sum() == pytest.approx(1.0)
    x = np.arange(-8, 9)
    assert np.sum(w * x ** 2) == pytest.approx(4.0, rel=1e-3)  # variance sigma^2
    assert np.array_equal(gaussian_smooth(line, 0.0), line)
