"""The tool path's numerical building blocks (layla_planner.geometry) against SciPy's own."""

import numpy as np
import pytest
from scipy.interpolate import BSpline, make_interp_spline

from layla_planner.geometry import (
    Collocation,
    ToolPath,
    UniformPieces,
    closest_parameters,
    grid_values,
    hermite_inverse,
    interpolating_spline,
)


def _sites(n: int, rng) -> np.ndarray:
    """Uniform sites as a tool path builds them: integer multiples of one step each side of 0."""
    step = 0.4 / (n - 60)
    return np.concatenate((-np.arange(30, 0, -1) * step, np.linspace(0.0, 0.4, n - 59), 0.4 + np.arange(1, 30) * step))


@pytest.mark.parametrize("n", [40, 300, 631])
def test_interpolating_spline_is_scipys(n):
    rng = np.random.default_rng(n)
    x = np.cumsum(rng.uniform(0.1, 1.0, n))
    y = rng.normal(size=(n, 6))
    for k in (3, 5):
        ref = make_interp_spline(x, y, k=k)
        got = interpolating_spline(x, y, k)
        np.testing.assert_array_equal(got.t, ref.t)
        np.testing.assert_allclose(got.c, ref.c, rtol=0, atol=1e-12 * np.abs(ref.c).max())
    # one factorisation, several right-hand sides: the same coefficients as one solve each
    col = Collocation(x, 5)
    np.testing.assert_array_equal(col.spline(y[:, :3]).c, interpolating_spline(x, y[:, :3], 5).c)


@pytest.mark.parametrize("n", [25, 120, 631])
@pytest.mark.parametrize("nu", [0, 1, 2])
def test_grid_values_are_the_splines_values(n, nu):
    rng = np.random.default_rng(n + nu)
    x = _sites(n, rng) if n > 60 else np.linspace(-0.1, 0.3, n)
    spl = interpolating_spline(x, np.cumsum(rng.normal(size=(n, 3)), axis=0) * 1e-3, 5)
    grid = np.linspace(x[0], x[-1], 4 * (n - 1) + 1)
    ref = spl(grid, nu)
    np.testing.assert_allclose(grid_values(spl, x, 4, nu, grid), ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_grid_values_with_a_short_last_interval():
    """Every 4th site and the last (a tool path's projected samples): uniform but the last."""
    rng = np.random.default_rng(3)
    uu = _sites(403, rng)
    sub = np.unique(np.concatenate((np.arange(0, len(uu), 4), [len(uu) - 1])))
    assert uu[sub][-1] - uu[sub][-2] < uu[sub][1] - uu[sub][0]
    spl = interpolating_spline(uu[sub], rng.normal(size=(len(sub), 6)), 5)
    ref = spl(uu)
    np.testing.assert_allclose(grid_values(spl, uu[sub], 4, 0, uu), ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_hermite_inverse_inverts_the_arc_length():
    """u(s) of a curve whose arc length is known in closed form: s(u) = u + 0.1 sin(u)."""
    u = np.linspace(0.0, 3.0, 3001)
    s = u + 0.1 * np.sin(u)
    speed = 1.0 + 0.1 * np.cos(u)
    s_at = np.linspace(0.0, s[-1], 777)
    got = hermite_inverse(s, u, speed, s_at)
    np.testing.assert_allclose(got + 0.1 * np.sin(got), s_at, rtol=0, atol=1e-14)
    # the slope too (the path's speed is its derivative): du/ds = 1/speed
    h = 1e-6
    slope = (hermite_inverse(s, u, speed, s_at[1:-1] + h) - hermite_inverse(s, u, speed, s_at[1:-1] - h)) / (2 * h)
    np.testing.assert_allclose(slope, 1.0 / (1.0 + 0.1 * np.cos(got[1:-1])), rtol=1e-9)


def test_closest_parameters_of_a_helix():
    t = np.linspace(0.0, 4.0, 60)
    helix = np.column_stack((np.cos(t), np.sin(t), 0.2 * t))
    spl = make_interp_spline(t, helix, k=5)
    u_true = np.array([0.05, 2.0, 3.9])
    normal = np.column_stack((np.cos(u_true), np.sin(u_true), np.zeros(3)))  # ⊥ the tangent
    p = spl(u_true) + 0.01 * normal
    got = closest_parameters(spl, p, u_true + np.array([0.02, -0.03, 0.01]))
    np.testing.assert_allclose(got, u_true, atol=1e-7)
    assert isinstance(spl, BSpline)


@pytest.mark.parametrize("n", [12, 20, 45, 631])
def test_uniform_pieces_are_the_splines_values(n):
    """The piecewise-polynomial form of a spline on uniform sites: every derivative, in and beyond
    the sites, sorted or not (too few sites for uniform spans: the spline itself)."""
    rng = np.random.default_rng(n)
    x = _sites(n, rng) if n > 60 else np.linspace(-0.1, 0.3, n)
    spl = interpolating_spline(x, np.cumsum(rng.normal(size=(n, 3)), axis=0) * 1e-3, 5)
    pieces = UniformPieces(spl, x)
    assert pieces.ok == (n >= 20)
    for xp in (np.linspace(x[0] - 0.01, x[-1] + 0.01, 4 * n + 1), rng.uniform(x[0], x[-1], 50)):
        for nu in range(4):
            ref = spl(xp, nu)
            np.testing.assert_allclose(pieces(xp, nu), ref, rtol=0, atol=1e-13 * np.abs(ref).max())


def test_tool_path_columns_are_the_curves():
    rng = np.random.default_rng(9)
    s = np.linspace(-0.1, 0.5, 200)
    curve = interpolating_spline(s, rng.normal(size=(200, 9)), 5)
    path = ToolPath(curve, -0.1, 0.5, 0.4, None)  # type: ignore[arg-type]
    at = rng.uniform(-0.1, 0.5, 30)
    np.testing.assert_array_equal(path.position(at), curve(at)[:, :3])
    np.testing.assert_array_equal(path.position(at, 2), curve(at, 2)[:, :3])
    np.testing.assert_array_equal(path.heading(at), curve(at)[:, 3:6])
    np.testing.assert_array_equal(path.normal(at), curve(at)[:, 6:])
    assert path.position(0.1).shape == (3,)


def test_row_norms_are_numpys_norms_bit_for_bit():
    """``transforms.row_norms``: the arithmetic of ``np.linalg.norm(v, axis=-1)`` exactly, for
    3-vectors (their own branch) and any other width, with and without ``keepdims``."""
    from layla_planner.transforms import row_norms

    rng = np.random.default_rng(11)
    for shape in ((1000, 3), (7, 3), (40, 9, 3), (3,), (500, 2), (60, 6), (5, 4, 9)):
        v = rng.standard_normal(shape) * 10.0 ** rng.uniform(-6, 3, shape[:-1] + (1,))
        assert np.array_equal(row_norms(v), np.linalg.norm(v, axis=-1)), shape
        assert np.array_equal(row_norms(v, keepdims=True), np.linalg.norm(v, axis=-1, keepdims=True)), shape
