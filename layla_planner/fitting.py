"""Smoothing fit of a course centerline: waypoints → quintic B-spline.

The waypoints of a design tool are grid crossings of the real centerline: unevenly spaced,
rounded to 1 µm, sometimes noisy. Interpolating them makes the tangent (and so the tool
orientation) oscillate. We fit a *penalised* quintic B-spline (a P-spline: uniform knots every
10 mm, penalty on the integral of the squared third derivative, i.e. on changes of curvature) and pick
the smoothing weight λ by a bounded bisection: the smoothest curve whose largest deviation from
the waypoints stays within the tolerance. The tolerance is the configured target on clean input,
raised to 3 σ when the waypoints carry measurable noise σ. Where the waypoints zig-zag (the
staircase some design tools produce on ±45° plies) a second bisection smooths further, until the
curve turns no tighter than a tow can be steered (0.2 m radius): the deviation then grows and is
reported, and the planner decides whether it is acceptable. Each candidate is one symmetric
banded linear solve, so the fit cannot diverge, and fixed iteration counts bound its cost.

Units: metres; the curve parameter ``u`` is the cumulative chord length of the waypoints (m).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline
from scipy.linalg.lapack import dpbsv

from .surface import cross, geodesic_curvature
from .transforms import row_norms

DEGREE = 5
PENALTY_ORDER = 3
#: Deviation tolerance never exceeds this, however jagged the input (m); the planner has its
#: own, stricter acceptance limit.
MAX_TOLERANCE = 5e-3
BISECTION_STEPS = 11
#: Range of the dimensionless smoothing weight searched, log10.
LOG_LAMBDA_MIN, LOG_LAMBDA_MAX = -4.0, 6.0
#: A fit longer than the waypoint polyline by more than this fraction is taken as wiggling.
MAX_EXCESS_LENGTH = 0.01
#: Tightest tow steering radius the fit allows (m).
MIN_STEERING_RADIUS = 0.2


@dataclass(frozen=True)
class CourseFit:
    """A smoothed course centerline.

    Attributes:
        spline: vector-valued B-spline c(u) → (3,) position in the laminate frame, m.
        u: chord parameter of each (kept) waypoint, m; ``u[0] = 0``.
        points: the waypoints that were fitted (N, 3), after removal of exact duplicates.
        kept: indices of those waypoints in the course as given.
        max_dev, mean_dev: deviation |c(u_i) − p_i| at the waypoints, m.
        tolerance: the deviation bound the smoothing was chosen for, m.
        noise: estimated waypoint noise σ, m.
        lam: chosen smoothing weight (0 for interpolation).
        method: 'p-spline', 'interpolation' or 'line'.
        max_curvature: largest steering (in-plane) curvature of the fitted curve, 1/m.
        max_bend: largest total curvature (steering and over the mold), 1/m, at ``u_bend``.
    """

    spline: BSpline
    u: np.ndarray
    points: np.ndarray
    kept: np.ndarray
    max_dev: float
    mean_dev: float
    tolerance: float
    noise: float
    lam: float
    method: str
    max_curvature: float = 0.0
    max_bend: float = 0.0
    u_bend: float = 0.0


def chord_parameter(points: np.ndarray) -> np.ndarray:
    """Cumulative chord length (N,) of a polyline (N, 3), starting at 0."""
    return np.concatenate(([0.0], np.cumsum(row_norms(np.diff(points, axis=0)))))


def drop_duplicates(points: np.ndarray, tol: float) -> np.ndarray:
    """Indices of waypoints to keep: each at least ``tol`` (m) from the previous kept one.

    Vectorised for the common case (isolated duplicates); the last waypoint is always kept
    (replacing the previous kept one if they are closer than ``tol``).
    """
    n = len(points)
    if n < 2:
        return np.arange(n)
    d = row_norms(np.diff(points, axis=0))
    keep = np.concatenate(([True], d >= tol))
    idx = np.flatnonzero(keep)
    # a run of several tiny steps may add up beyond tol: keep it simple and re-check once
    if len(idx) > 1:
        d2 = row_norms(np.diff(points[idx], axis=0))
        idx = idx[np.concatenate(([True], d2 >= tol))]
    if idx[-1] != n - 1:
        if len(idx) > 1 and np.linalg.norm(points[-1] - points[idx[-1]]) < tol:
            idx[-1] = n - 1
        else:
            idx = np.append(idx, n - 1)
    return idx


def estimate_noise(points: np.ndarray, u: np.ndarray) -> float:
    """Robust estimate of waypoint noise σ (m) across the course: deviation of each point from
    the cubic through its two neighbours on either side (curvature-insensitive), scaled by the
    noise gain of that predictor, its lateral and height components taken as medians (the larger
    is returned). Returns 0 for fewer than 5 waypoints."""
    n = len(points)
    if n < 5:
        return 0.0
    x = u
    i = np.arange(2, n - 2)
    nodes = np.stack([x[i - 2], x[i - 1], x[i + 1], x[i + 2]], axis=1)  # (m, 4)
    xi = x[i][:, None]
    # Lagrange weights w_a = ∏_{b≠a} (x_i − n_b)/(n_a − n_b), the three factors in ascending b
    r = ((xi - nodes[:, _LAG_B]) / (nodes[:, _LAG_A] - nodes[:, _LAG_B])).reshape(-1, 4, 3)
    w = r[:, :, 0] * r[:, :, 1] * r[:, :, 2]
    pred = (
        w[:, 0, None] * points[i - 2]
        + w[:, 1, None] * points[i - 1]
        + w[:, 2, None] * points[i + 1]
        + w[:, 3, None] * points[i + 2]
    )
    r = points[i] - pred
    chord = points[i + 1] - points[i - 1]
    chord /= np.maximum(row_norms(chord, keepdims=True), 1e-12)
    r = r - np.add.reduce(r * chord, axis=1, keepdims=True) * chord  # across the course only
    gain = np.sqrt(1.0 + np.add.reduce(w * w, axis=1))[:, None]
    # per component (lateral in the plane, and height) the median of |N(0, σ²)| is 0.674 σ
    up = np.array([0.0, 0.0, 1.0])
    lateral = cross(up, chord)
    lateral /= np.maximum(row_norms(lateral, keepdims=True), 1e-12)
    comps = np.stack([np.add.reduce(r * lateral, axis=1), r[:, 2]], axis=1) / gain
    sigma = _column_medians(np.abs(comps)) / 0.674
    return float(sigma.max())


#: The (a, b) pairs, b ≠ a, of :func:`estimate_noise`'s Lagrange weights, a-major.
_LAG_A = np.repeat(np.arange(4), 3)
_LAG_B = np.array([b for a in range(4) for b in range(4) if b != a])


def _column_medians(x: np.ndarray) -> np.ndarray:
    """``np.median(x, axis=0)`` of x (m, d) (the same values: the middle one, or the two middle
    ones' sum halved), by one sort — np.median's checks cost more than the sort of a course's
    few waypoints. NaNs go to np.median (its NaN result)."""
    m = len(x)
    s = np.sort(x, axis=0)
    if np.isnan(s[-1]).any():
        return np.median(x, axis=0)
    h = m // 2
    return s[h] if m % 2 else (s[h - 1] + s[h]) / 2.0


def _uniform_knots(u_end: float, n_intervals: int, k: int) -> np.ndarray:
    inner = np.linspace(0.0, u_end, n_intervals + 1)
    return np.concatenate((np.zeros(k), inner, np.full(k, u_end)))


@lru_cache(maxsize=64)
def _unit_derivative_penalty(n_intervals: int, k: int, order: int) -> np.ndarray:
    """Ω_ij = ∫₀¹ B_i^(r)(u) B_j^(r)(u) du for the uniform clamped knots on [0, 1] (exact:
    Gauss-Legendre with k+1 nodes per knot interval integrates the polynomial product)."""
    t = _uniform_knots(1.0, n_intervals, k)
    nc = len(t) - k - 1
    xs, ws = np.polynomial.legendre.leggauss(k + 1)
    edges = np.linspace(0.0, 1.0, n_intervals + 1)
    a, b = edges[:-1], edges[1:]
    x = ((b - a)[:, None] * (xs + 1.0) / 2.0 + a[:, None]).ravel()
    w = ((b - a)[:, None] * ws / 2.0).ravel()
    D = BSpline(t, np.eye(nc), k)(x, order)  # (len(x), nc)
    return D.T @ (w[:, None] * D)


def derivative_penalty(n_intervals: int, length: float, k: int, order: int) -> np.ndarray:
    """Ω for uniform clamped knots on [0, length]: ∫ (c^(r))² du = cᵀ Ω c (scales as L^(1−2r))."""
    return _unit_derivative_penalty(n_intervals, k, order) * length ** (1 - 2 * order)


def _to_upper_banded(A: np.ndarray, bw: int) -> np.ndarray:
    n = A.shape[0]
    ab = np.zeros((bw + 1, n))
    for d in range(bw + 1):
        ab[bw - d, d:] = np.diagonal(A, d)
    return ab


def fit_centerline(
    points: np.ndarray,
    tolerance: float = 0.15e-3,
    exact: bool = False,
    knot_spacing: float = 10e-3,
    min_radius: float = MIN_STEERING_RADIUS,
    normals: np.ndarray | None = None,
) -> CourseFit:
    """Fit a quintic B-spline c(u) to course waypoints (N, 3) in the laminate frame.

    Args:
        points: waypoints in travel order, m.
        tolerance: target maximum deviation from the waypoints on clean input, m.
        exact: interpolate the (de-duplicated) waypoints instead of smoothing.
        knot_spacing: spacing of the uniform knots of the smoothing spline, m.
        min_radius: tightest turning radius a tow can be steered along, m: where the waypoints
            zig-zag more tightly, the fit smooths them out (and deviates more).
        normals: mold normals (N, 3) at the waypoints, for the steering (geodesic) curvature;
            None: the laminate +z.

    Raises:
        ValueError: fewer than two distinct waypoints.
    """
    return CenterlineFitter(points, exact, knot_spacing, min_radius, normals).fit(tolerance)


class CenterlineFitter:
    """The fits of one course's waypoints (arguments of :func:`fit_centerline`) for any
    tolerance: what depends on the waypoints only (duplicates, chord parameter, noise, the
    P-spline's matrices and each smoothing weight's solve) is computed once, so a refit at
    another tolerance (the planner's speed-for-deviation trade) costs only its bisection.

    Raises:
        ValueError: fewer than two distinct waypoints.
    """

    def __init__(
        self,
        points: np.ndarray,
        exact: bool = False,
        knot_spacing: float = 10e-3,
        min_radius: float = MIN_STEERING_RADIUS,
        normals: np.ndarray | None = None,
    ) -> None:
        points = np.asarray(points, float)
        self.exact = exact
        self.kept = drop_duplicates(points, 2e-4 if exact else 1e-6)
        self.points = points[self.kept]
        self.normals = None if normals is None else np.asarray(normals, float)[self.kept]
        if len(self.points) < 2:
            raise ValueError("fewer than two distinct waypoints")
        self.u = chord_parameter(self.points)
        self.knot_spacing = knot_spacing
        self.min_radius = min_radius
        self._problem: PSplineProblem | None = None
        self._sigma: float | None = None

    def fit(self, tolerance: float = 0.15e-3) -> CourseFit:
        """The fit for ``tolerance`` (m): as :func:`fit_centerline`."""
        u, p, kept, nrm = self.u, self.points, self.kept, self.normals
        L = float(u[-1])
        n = len(p)
        if n == 2:
            spl = make_interp_spline(u, p, k=1)
            return CourseFit(spl, u, p, kept, 0.0, 0.0, tolerance, 0.0, 0.0, "line")
        if self.exact:
            k = min(DEGREE, n - 1)
            spl = make_interp_spline(u, p, k=k)
            return CourseFit(
                spl,
                u,
                p,
                kept,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                "interpolation",
                *curve_max_curvature(spl, L, u_nodes=u, normals=nrm),
            )
        if self._problem is None:
            self._sigma = estimate_noise(p, u)
            self._problem = PSplineProblem(u, p, self.knot_spacing, 1.0 / self.min_radius, normals=nrm)
        sigma = float(self._sigma or 0.0)
        tol = float(min(max(tolerance, 3.0 * sigma), MAX_TOLERANCE))
        spl, lam, dev = self._problem.fit(tol)
        return CourseFit(
            spl,
            u,
            p,
            kept,
            float(dev.max()),
            float(dev.mean()),
            tol,
            sigma,
            lam,
            "p-spline",
            *curve_max_curvature(spl, L, u_nodes=u, normals=nrm),
        )


def steering_curvature(d1: np.ndarray, d2: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """In-plane (geodesic) curvature (n,), 1/m, from derivatives c′, c″ (n, 3) of a curve on a
    mold with unit normals (n, 3) (None: the laminate +z): how sharply the tow is *steered*.
    The normal component (the tow following a curved mold) does not count
    (:func:`layla_planner.surface.geodesic_curvature`)."""
    return geodesic_curvature(d1, d2, normals)


def normals_along(u: np.ndarray, normals: np.ndarray | None, x: np.ndarray) -> np.ndarray | None:
    """Unit normals (len(x), 3) at parameters x, linearly interpolated from normals (N, 3) given
    at the waypoint parameters u (None stays None)."""
    if normals is None:
        return None
    n = np.stack([np.interp(x, u, normals[:, j]) for j in range(3)], axis=1)
    return n / np.maximum(row_norms(n, keepdims=True), 1e-12)


def curve_max_curvature(
    spl: BSpline, u_end: float, n: int = 400, u_nodes: np.ndarray | None = None, normals: np.ndarray | None = None
) -> tuple[float, float, float]:
    """Largest steering curvature |κ_g| and total curvature |κ| (1/m) of a curve c(u) on
    [0, u_end] from n samples, and the parameter u (m) where |κ| is largest. ``normals`` (N, 3)
    at ``u_nodes``: the mold normals along the curve (None: laminate +z)."""
    u = np.linspace(0.0, u_end, n)
    d1, d2 = spl(u, 1), spl(u, 2)
    sp = np.maximum(row_norms(d1), 1e-12)
    kap = row_norms(cross(d1, d2)) / sp**3
    i = int(np.argmax(kap))
    nrm = normals_along(u_nodes, normals, u) if normals is not None else None
    return float(np.abs(steering_curvature(d1, d2, nrm)).max()), float(kap[i]), float(u[i])


def penalised_fit(
    u: np.ndarray,
    values: np.ndarray,
    tol: float,
    knot_spacing: float = 10e-3,
    max_curvature: float | None = None,
    normal_distance: bool = True,
    normals: np.ndarray | None = None,
    length_guard: bool = True,
) -> tuple[BSpline, float, np.ndarray]:
    """Smoothest quintic P-spline v(u) with max |v(u_i) − values_i| ≤ tol (bounded bisection).

    Args:
        u: increasing parameter (N,), m (chord length).
        values: samples (N, d).
        tol: deviation bound, in the units of ``values``.
        normal_distance: measure a sample's deviation across the curve (to first order its
            distance from the curve), ignoring the part along it — the chord parameter of
            uneven, noisy waypoints is itself noisy. False: plain |v(u_i) − values_i|.
        max_curvature: if given (1/m), smooth further until the curve's steering curvature
            (:func:`steering_curvature`) stays below it — waypoints that zig-zag (staircase digitisation) otherwise give a curve no tow
            can be steered along. The deviation then exceeds ``tol``; callers check it.
        normals: mold normals (N, 3) at u for that steering curvature (None: laminate +z).
        length_guard: smooth further while the fit is much longer than the samples' polyline (a
            curve oscillating between waypoints). False for samples that are not a curve in
            space (unit normals: their polyline is short and the guard smoothed six-column
            normals to the stiffest fit, 1.5° off the given ones at a course's end).
    Returns:
        (spline, λ, deviations (N,)). When even the least smoothing misses ``tol``, the least
        smoothed fit is returned.
    """
    return PSplineProblem(u, values, knot_spacing, max_curvature, normal_distance, normals, length_guard).fit(tol)


class PSplineProblem:
    """The P-spline fit of samples ``values`` (N, d) at ``u`` (N,) (arguments of
    :func:`penalised_fit`) for any tolerance: the knots, design and penalty matrices are set up
    once and each smoothing weight's banded solve is kept, so fits at several tolerances share
    them (the bisections of two tolerances start alike)."""

    def __init__(
        self,
        u: np.ndarray,
        values: np.ndarray,
        knot_spacing: float = 10e-3,
        max_curvature: float | None = None,
        normal_distance: bool = True,
        normals: np.ndarray | None = None,
        length_guard: bool = True,
    ) -> None:
        k = DEGREE
        self.length_guard = length_guard
        L = float(u[-1] - u[0])
        n_int = int(max(np.ceil(L / knot_spacing), 4))
        t = _uniform_knots(L, n_int, k) + u[0]
        nc = len(t) - k - 1
        # every basis function at once (a spline whose coefficients are the identity): its values
        # and derivatives at any x, bit-identical to BSpline.design_matrix's dense rows and made
        # once (a design matrix and a BSpline per use were a third of a small course's fit)
        basis = BSpline.construct_fast(t, np.eye(nc), k)
        B = basis(u)  # (n, nc): small, dense is faster
        BtB = B.T @ B
        self.Bty = B.T @ values
        # penalty: integral of the squared third derivative (changes of curvature), normalised so
        # that λ is dimensionless
        P = derivative_penalty(n_int, L, k, PENALTY_ORDER)
        P = P * (np.trace(BtB) / np.trace(P))
        ridge = 1e-12 * np.trace(BtB) / nc  # keeps the system positive definite at λ → 0
        self.BtB_banded = _to_upper_banded(BtB + ridge * np.eye(nc), k)
        self.P_banded = _to_upper_banded(P, k)
        x_check = np.linspace(u[0], u[-1], 4 * len(u) + 1)
        self.B0 = basis(x_check)
        self.max_curvature = max_curvature
        if max_curvature is not None:
            self.B1 = basis(x_check, 1)
            self.B2 = basis(x_check, 2)
            self.n_check = normals_along(u, normals, x_check)
        self.normal_distance = normal_distance
        if normal_distance:
            self.Bu1 = basis(u, 1)
        self.t, self.k, self.B, self.values = t, k, B, values
        self._solved: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def solve(self, log_lam: float) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients (nc, d) and deviations (N,) of the fit with weight 10^log_lam (kept:
        do not modify them)."""
        got = self._solved.get(log_lam)
        if got is not None:
            return got
        # LAPACK's banded Cholesky solve, as scipy.linalg.solveh_banded calls it (without its checks)
        _, c, info = dpbsv(self.BtB_banded + 10.0**log_lam * self.P_banded, self.Bty, lower=0, overwrite_ab=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"P-spline system not positive definite (LAPACK pbsv info {info})")
        r = self.B @ c - self.values
        if self.normal_distance:  # distance to the curve, not to c(u_i): drop the part along it
            tng = self.Bu1 @ c
            tng /= np.maximum(row_norms(tng, keepdims=True), 1e-12)
            r = r - np.add.reduce(r * tng, axis=1, keepdims=True) * tng
        got = self._solved[log_lam] = (c, row_norms(r))
        return got

    def too_curved(self, c: np.ndarray) -> bool:
        assert self.max_curvature is not None
        return float(np.abs(steering_curvature(self.B1 @ c, self.B2 @ c, self.n_check)).max()) > self.max_curvature

    def fit(self, tol: float) -> tuple[BSpline, float, np.ndarray]:
        """(spline, λ, deviations (N,)) of the smoothest fit within ``tol``: :func:`penalised_fit`."""
        solve, too_curved, values = self.solve, self.too_curved, self.values
        # bracket in log10 λ: the top is "almost a parabola"; below the bottom the fit would be an
        # interpolation of whatever the knots allow, not a smoothing fit any more
        lo, hi = LOG_LAMBDA_MIN, LOG_LAMBDA_MAX
        c_lo, dev_lo = solve(lo)
        tol = max(tol, 1.1 * float(dev_lo.max()))  # even the least smoothing misses tol: aim at it
        best = (c_lo, dev_lo, lo)
        c_hi, dev_hi = solve(hi)
        if dev_hi.max() <= tol:
            best = (c_hi, dev_hi, hi)
        else:
            for _ in range(BISECTION_STEPS):
                mid = 0.5 * (lo + hi)
                c, dev = solve(mid)
                if dev.max() <= tol:
                    lo, best = mid, (c, dev, mid)
                else:
                    hi = mid
        if self.max_curvature is not None and too_curved(best[0]) and best[2] < LOG_LAMBDA_MAX:
            lo, hi = best[2], LOG_LAMBDA_MAX
            c_hi, dev_hi = solve(hi)
            best = (c_hi, dev_hi, hi)
            for _ in range(BISECTION_STEPS):
                mid = 0.5 * (lo + hi)
                c, dev = solve(mid)
                if too_curved(c):
                    lo = mid
                else:
                    hi, best = mid, (c, dev, mid)
        c_best, dev_best, log_lam = best
        # never hand on a divergent curve: one much longer than the waypoint polyline oscillates
        # between the waypoints; smooth more (a decade at a time) until it does not
        chord = float(np.add.reduce(row_norms(np.diff(values, axis=0))))
        while self.length_guard and log_lam < LOG_LAMBDA_MAX:
            pts = self.B0 @ c_best
            if float(np.add.reduce(row_norms(np.diff(pts, axis=0)))) <= chord * (1.0 + MAX_EXCESS_LENGTH):
                break
            log_lam = min(log_lam + 1.0, LOG_LAMBDA_MAX)
            c_best, dev_best = solve(log_lam)
        # as BSpline(t, c, k) makes it, without its checks of the knots set up here
        spline = BSpline.construct_fast(self.t, np.ascontiguousarray(c_best, dtype=float), self.k, extrapolate=True)
        return spline, float(10.0**log_lam), dev_best
