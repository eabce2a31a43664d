"""Synthetic courses of the kinds real design tools produce (for tests the planner has not seen).

Each generator returns waypoints (N, 3) in the laminate frame, m, inside x 0–0.6, y 0–0.4.
"""

from __future__ import annotations

import numpy as np

from layla_planner.laminate import Course


def grid_crossings(curve: np.ndarray, spacing: float = 0.02) -> np.ndarray:
    """Waypoints where a dense curve (M, 3) crosses the lines x = k·spacing or y = k·spacing,
    plus its ends: unevenly spaced, with near-duplicates where both lines meet (as in the
    shipped files)."""
    pts = [curve[0]]
    cell = np.floor(curve[:, :2] / spacing)
    for i in range(1, len(curve)):
        for axis in (0, 1):
            if cell[i, axis] != cell[i - 1, axis]:
                line = max(cell[i, axis], cell[i - 1, axis]) * spacing
                a, b = curve[i - 1], curve[i]
                t = (line - a[axis]) / (b[axis] - a[axis])
                pts.append(a + t * (b - a))
    pts.append(curve[-1])
    return np.round(np.array(pts), 6)  # six decimals, as the design tool writes them


def variable_stiffness(T0: float = 0.0, T1: float = 30.0, y0: float = 0.1, n: int = 4000) -> np.ndarray:
    """A linearly varying fibre angle course (Gürdal's ⟨T0|T1⟩ path): the fibre angle
    θ(x) = T0 + (T1 − T0)|x − 0.3|/0.3 (degrees) changes linearly from the plate centre, so the
    curvature jumps sign at the centre (an inflection with a curvature jump)."""
    x = np.linspace(0.0, 0.6, n)
    th = np.radians(T0 + (T1 - T0) * np.abs(x - 0.3) / 0.3)
    y = y0 + np.concatenate(([0.0], np.cumsum(np.tan(0.5 * (th[1:] + th[:-1])) * np.diff(x))))
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def s_course_with_inflection(n: int = 4000) -> np.ndarray:
    """An S-shaped course (curvature changes sign), radius ≥ ~0.32 m."""
    x = np.linspace(0.05, 0.55, n)
    y = 0.2 + 0.02 * np.sin(2 * np.pi * (x - 0.05) / 0.5)
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def curvature_jump(n: int = 4000) -> np.ndarray:
    """Straight – arc (R = 0.5 m) – straight: the curvature jumps at the two joins (G1 only)."""
    R = 0.5
    L1, La, L2 = 0.15, 0.25, 0.15
    s = np.linspace(0.0, L1 + La + L2, n)
    heading = np.where(s < L1, 0.0, np.where(s < L1 + La, (s - L1) / R, La / R))
    ds = np.diff(s)
    h = 0.5 * (heading[1:] + heading[:-1])
    x = 0.02 + np.concatenate(([0.0], np.cumsum(np.cos(h) * ds)))
    y = 0.05 + np.concatenate(([0.0], np.cumsum(np.sin(h) * ds)))
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def dome_3d(n: int = 4000) -> np.ndarray:
    """A straight-in-plan course over a smooth bump: z = 0.04·exp(−((x − 0.3)/0.12)²)."""
    x = np.linspace(0.02, 0.58, n)
    y = 0.1 + 0.3 * (x - 0.02) / 0.56 * 0.5
    z = 0.04 * np.exp(-(((x - 0.3) / 0.12) ** 2))
    return np.stack([x, y, z], axis=1)


def circle_arc(radius: float = 0.5, angle: float = 0.6, count: int = 25) -> np.ndarray:
    """``count`` evenly spaced waypoints exactly on a circular arc (clean input)."""
    a = np.linspace(0.0, angle, count)
    return np.stack([0.05 + radius * np.sin(a), 0.05 + radius * (1 - np.cos(a)), np.zeros_like(a)], axis=1)


def noisy(points: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    """Add isotropic in-plane Gaussian noise (σ in m) to the waypoints (z kept)."""
    rng = np.random.default_rng(seed)
    out = points.copy()
    out[:, :2] += rng.normal(0.0, sigma, size=(len(points), 2))
    return out


def uneven_sample(curve: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` waypoints at random arc positions along a dense curve (ends kept)."""
    rng = np.random.default_rng(seed)
    idx = np.unique(np.concatenate(([0, len(curve) - 1], rng.integers(1, len(curve) - 1, count - 2))))
    return curve[idx]


def as_course(points: np.ndarray, layer: int = 1, course: int = 1, source: str = "synthetic") -> Course:
    points = np.asarray(points, float)
    return Course(
        source=source,
        layer=layer,
        course=course,
        line=1,
        points=points,
        normals=None,
        lines=np.arange(1, len(points) + 1),
    )
