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


def test_projection_with_an_offset_and_from_below(surface):
    """Newton's steps from either side of the mold and onto an offset surface: the foot is the
    point of the offset surface along the normal of the base surface's closest point."""
    rng = np.random.default_rng(6)
    xy = rng.uniform(-0.3, 0.3, (200, 2))
    foot0 = np.column_stack((xy, surface.height(xy)))
    n0 = surface.normal_xy(xy)
    for offset in (0.0, 0.004):
        p = foot0 + (offset + rng.uniform(-0.01, 0.03, (200, 1))) * n0
        foot, n = surface.project(p, offset)
        np.testing.assert_allclose(foot, foot0 + offset * n0, atol=1e-9)
        np.testing.assert_allclose(n, n0, atol=1e-8)
        np.testing.assert_allclose(surface.signed_distance(p, offset), np.sum((p - foot) * n, axis=1), atol=1e-12)


def test_projection_beyond_the_centre_of_curvature_stays_near():
    """Points above a concave trough farther than its radius (0.25 m): the distance's Hessian is
    not positive definite at the point below them (Newton would head for a maximum), the step
    is Gauss-Newton's, and no step leaves the disk the closest point lies in: the foot found is
    a surface point at most as far as the one straight below, and nearer ones converge."""
    rng = np.random.default_rng(8)
    p = rng.uniform(-0.3, 0.3, (3000, 3))
    p[:, 2] = 2.0 * p[:, 0] ** 2
    trough = fit_height_field(p, 0.04)
    q = np.array([[0.02, 0.0, 0.4], [-0.01, 0.05, 0.35], [0.02, 0.0, 0.2], [0.05, 0.0, 0.24], [0.1, 0.0, 0.02]])
    foot, n = trough.project(q)
    below = np.column_stack((q[:, :2], trough.height(q[:, :2])))
    assert np.all(np.linalg.norm(q - foot, axis=1) <= np.linalg.norm(q - below, axis=1) + 1e-12)
    np.testing.assert_allclose(foot[:, 2], trough.height(foot[:, :2]), atol=1e-15)
    d = q - foot
    tangential = np.linalg.norm(d - np.sum(d * n, axis=1, keepdims=True) * n, axis=1)
    assert tangential[2:].max() < 1e-9  # below the centre of curvature: the closest point
