"""Gap/overlap change between neighbouring courses: known displacements are measured back."""

from __future__ import annotations

import numpy as np

from layla_planner.coverage import layer_gaps, polyline_closest
from layla_planner.verify import polyline_distance


def _line(y: float, n: int = 30) -> np.ndarray:
    x = np.linspace(0.0, 0.4, n)
    return np.stack([x, np.full(n, y), np.zeros(n)], axis=1)


def test_known_shift_is_measured_where_it_is():
    a, b, c = _line(0.10), _line(0.12), _line(0.14)
    dense = np.linspace(0.0, 0.4, 401)
    laid_b = np.stack([dense, 0.12 + 0.3e-3 * np.exp(-(((dense - 0.25) / 0.02) ** 2)), np.zeros_like(dense)], axis=1)
    lg = layer_gaps(3, [(1, a, a), (2, b, laid_b), (3, c, c)])
    s = lg.summary()
    assert s["pairs"] == 2 and abs(s["spacing_median"] - 0.02) < 1e-9
    assert abs(abs(s["change_max"]) - 0.3e-3) < 5e-6  # the bump, against either neighbour
    assert abs(s["where"]["xyz"][0] - 0.25) < 3e-3
    p12, p23 = lg.pairs
    assert p12.change.max() > 0.29e-3 and p23.change.min() < -0.29e-3  # wider to 1, closer to 3
    far = np.abs(p12.stations[:, 0] - 0.25) > 0.1
    assert np.abs(p12.change[far]).max() < 1e-6  # unchanged away from the bump


def test_missing_course_breaks_the_neighbourhood_and_ends_are_skipped():
    a, c = _line(0.10), _line(0.14)
    lg = layer_gaps(1, [(1, a, a), (2, None, None), (3, c, c)])
    assert not lg.pairs and lg.summary()["stations"] == 0
    short = _line(0.12)[:10]  # a neighbour that stops: stations beyond its end are not compared
    lg = layer_gaps(1, [(1, a, a), (2, short, short)])
    assert lg.pairs[0].stations[:, 0].max() <= short[-1, 0] + 1e-9


def test_polyline_closest_agrees_with_brute_force():
    rng = np.random.default_rng(1)
    poly = np.cumsum(rng.normal(size=(20, 3)), axis=0)
    p = rng.normal(size=(50, 3)) * 3
    d, foot, _ = polyline_closest(p, poly)
    t = np.linspace(0, 1, 2001)[:, None]
    dense = np.concatenate([a + t * (b - a) for a, b in zip(poly[:-1], poly[1:])])
    brute = np.linalg.norm(p[:, None] - dense[None], axis=2).min(axis=1)
    assert np.allclose(d, brute, atol=5e-3)
    assert np.allclose(np.linalg.norm(p - foot, axis=1), d)
    assert np.array_equal(polyline_distance(p, poly), d)


def test_polyline_closest_tree_path_on_dense_curves():
    """Long polylines go through the k-d tree: same answer as the exhaustive search."""
    s = np.linspace(0.0, 0.6, 601)
    curve = np.stack([s, 0.1 * np.sin(6 * s), 0.02 * s], axis=1)
    rng = np.random.default_rng(2)
    p = curve[rng.integers(0, 601, 300)] + rng.normal(scale=0.01, size=(300, 3))
    d, foot, inner = polyline_closest(p, curve)
    a, ab = curve[:-1], np.diff(curve, axis=0)
    t = np.clip(np.einsum("nsk,sk->ns", p[:, None] - a, ab) / np.sum(ab * ab, axis=1), 0, 1)
    brute = np.linalg.norm(p[:, None] - (a + t[..., None] * ab), axis=2).min(axis=1)
    np.testing.assert_allclose(d, brute, rtol=0, atol=1e-12)
    assert inner[np.abs(p[:, 0] - 0.3) < 0.2].all()  # far from the ends: interior feet
