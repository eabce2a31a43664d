"""The mold height field's own evaluator (a polynomial per knot cell) against SciPy's B-spline."""

import pickle

import numpy as np
import pytest

from layla_planner.surface import HeightField, fit_height_field

DERIVATIVES = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]


@pytest.fixture(scope="module")
def surface() -> HeightField:
    rng = np.random.default_rng(7)
    p = rng.uniform(-0.3, 0.3, (3000, 3))
    p[:, 2] = 0.05 * np.sin(5 * p[:, 0]) * np.cos(3 * p[:, 1]) + 0.02 * p[:, 0] * p[:, 1]
    return fit_height_field(p, 0.04)


@pytest.mark.parametrize("nu", DERIVATIVES)
def test_height_and_derivatives_match_scipy_inside_the_knots(surface, nu):
    xy = np.random.default_rng(1).uniform(-0.44, 0.44, (4000, 2))  # the knots span ±0.45
    ref = surface.spline(xy, nu=nu)
    got = surface.height(xy, nu)
    assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max() + 1e-15


@pytest.mark.parametrize("nu", DERIVATIVES)
def test_beyond_the_knots_the_boundary_polynomials_continue(surface, nu):
    # the approach and lift of an outer course may reach past the fitted domain (its margin is
    # 0.15 m; 50 mm beyond it here)
    xy = np.random.default_rng(2).uniform(-0.5, 0.5, (4000, 2))
    xy = xy[np.abs(xy).max(axis=1) > 0.45]
    ref = surface.spline(xy, nu=nu)
    got = surface.height(xy, nu)
    assert np.abs(got - ref).max() <= 1e-9 * np.abs(ref).max()


def test_one_pass_gives_what_each_derivative_gives(surface):
    xy = np.random.default_rng(3).uniform(-0.4, 0.4, (500, 2))
    values = surface.evaluate(xy, 2)
    for v, nu in zip(values, DERIVATIVES):
        one = surface.height(xy, nu)
        assert np.abs(v - one).max() <= 1e-13 * np.abs(one).max()


def test_projection_is_the_closest_point(surface):
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.3, 0.3, (200, 2))
    foot0 = np.column_stack((xy, surface.height(xy)))
    p = foot0 + rng.uniform(0.0, 0.02, (200, 1)) * surface.normal_xy(xy)  # up to 20 mm above
    foot, n = surface.project(p)
    np.testing.assert_allclose(foot, foot0, atol=1e-9)
    # the offset from the foot is along the normal there
    d = p - foot
    resid = d - np.sum(d * n, axis=1, keepdims=True) * n
    assert np.abs(resid).max() < 1e-9


def test_plane_and_pickle(surface):
    plane = HeightField.plane(0.012, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    xy = np.random.default_rng(5).uniform(-1.2, 1.2, (100, 2))
    np.testing.assert_allclose(plane.height(xy), 0.012, atol=1e-15)
    np.testing.assert_allclose(plane.normal_xy(xy), np.tile([0.0, 0.0, 1.0], (100, 1)), atol=1e-15)
    back = pickle.loads(pickle.dumps(surface))  # the worker processes get it pickled
    np.testing.assert_array_equal(back.evaluate(xy, 2), surface.evaluate(xy, 2))
    with pytest.raises(ValueError):
        surface.height(xy, (2, 1))
