"""Tool path of a course: fitted centerline laid on the mold + soft approach/retract, in arc length.

The fitted centerline (see :mod:`layla_planner.fitting`) is continued at both ends (its
third-order Taylor continuation, C³ at the join) by
  1. an *extension* (default 30 mm) on the mold — the roller is on the mold, the tow not
     yet/no longer fed, and
  2. a *lift* (default 70 mm) on which the tool rises along the mold normal, its height growing
     C³-smoothly (quintic-smoothstep slope up to 10°, steeper if needed) to the lift height
     (``process.lift_height``, default 10 mm) at the end,
and the whole curve is laid on the mold surface (closest points, :mod:`layla_planner.surface`),
re-sampled at uniform arc length and interpolated by one quintic B-spline p(s). Position,
tangent, normal and their derivatives to the third are continuous across every join, so the
joints' jerk is too and a course plans at the speed its own geometry allows.

Frames (laminate frame, metres): tool x = −heading (the travel direction of the tow on the mold;
on the lift the tool keeps its attitude: it glides, it does not pitch), z = −surface normal
(into the mold), y = z × x. Without a surface the normal is the given per-waypoint normals
(smoothed) or the laminate +z, made orthogonal to the heading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from .fitting import CourseFit, penalised_fit
from .surface import cross
from .transforms import row_norms

#: Arc-length spacing of the samples the final quintic interpolates (m).
SAMPLE_SPACING = 2e-3
#: Below this the curvature of an end is treated as zero (1/m).
KAPPA_EPS = 1e-9
#: Half-width of the densely sampled window around the start of each lift (m).
JOIN_WINDOW = 0.012
#: End curvature kept by the extension at most (1/m): tows are not steered tighter than ~0.2 m.
KAPPA_KEEP = 5.0
#: Where the approach or lift leaves the area the mold's data cover (no mesh there: the surface
#: is the fit's continuation), the tool rises by an allowance for a mold that bends up there:
#: ½κD², D the distance beyond the data (from where the foot leaves the area less the area's
#: radius), κ this factor × the largest normal curvature along the course (a mold bending beyond
#: the data as sharply as anywhere along the course: the curvature at the end alone missed the
#: next wave of a wavy mold), at least the minimum (1/m: a mold bending at 0.5 m).
UNKNOWN_CURVATURE_FACTOR = 1.5
UNKNOWN_CURVATURE_MIN = 2.0
#: The allowance sets in C³-smoothly over this distance (m).
UNKNOWN_ONSET = 0.01


@dataclass(frozen=True)
class ToolPath:
    """The complete path of the tool centre point for one course, in the laminate frame.

    Attributes:
        curve: one quintic B-spline of s with 9 columns: position p(s) (m; s is arc length, 0
            at the deposit start), travel direction h(s) (≈ unit: the tangent on the course and
            the extensions, its in-plane part on the lifts; tool x = −h) and surface normal n(s)
            (≈ unit, ⊥ h; tool z = −n).
        s_start: approach start (< 0), m.
        s_end: retract end (> length), m.
        length: deposit length L, m; the deposit is s ∈ [0, L].
        fit: the centerline fit the path was built from.
        lift_height: height of the TCP above the mold at the end of the lifts, m (without
            :attr:`unknown_allowance`).
    """

    curve: BSpline
    s_start: float
    s_end: float
    length: float
    fit: CourseFit
    lift_height: float = 0.0
    unknown_allowance: float = 0.0
    """How much higher (m) the tool ends beyond the area where the mold is known (the larger end):
    :func:`unknown_allowance`, on top of ``lift_height``."""

    def position(self, s: np.ndarray, nu: int = 0) -> np.ndarray:
        """p(s) or its ``nu``-th derivative, (K, 3)."""
        return _ev(self.columns(0, 3), s, nu)

    def heading(self, s: np.ndarray) -> np.ndarray:
        """Travel direction h(s), (K, 3), not normalised."""
        return _ev(self.columns(3, 6), s)

    def normal(self, s: np.ndarray) -> np.ndarray:
        """Surface normal n(s), (K, 3), not normalised."""
        return _ev(self.columns(6, 9), s)

    def columns(self, first: int, stop: int) -> BSpline:
        """The spline of columns ``first:stop`` of :attr:`curve` (the same values, evaluated
        without the other columns), made once per path (the planner's stages evaluate the
        position and the normal many times)."""
        cache = self.__dict__.setdefault("_columns", {})  # frozen: the cache is not a field
        key = (first, stop)
        if key not in cache:
            cache[key] = _columns(self.curve, first, stop)
        return cache[key]


def interpolating_spline(x: np.ndarray, y: np.ndarray, k: int) -> BSpline:
    """The not-a-knot B-spline of degree k through (x (n,) strictly increasing, y (n, …)):
    ``scipy.interpolate.make_interp_spline(x, y, k)`` computed the same way (its knots, its
    collocation matrix, LAPACK's banded solve: the same coefficients) without its per-call
    argument handling, which costs a third of a call at the sizes of a tool path (five a path).
    Falls back to ``make_interp_spline`` where SciPy's internals are not as expected."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if _COLOC is None or k < 2 or x.ndim != 1 or len(x) != len(y) or len(x) <= k:
        return make_interp_spline(x, y, k=k)
    return Collocation(x, k).spline(y)


class Collocation:
    """The not-a-knot collocation matrix of degree k at sites x (n,) (strictly increasing, n > k),
    LU-factorised once (LAPACK ``gbtrf``): :meth:`spline` interpolates any data at those sites
    with a banded back-substitution (``gbtrs``) — ``gbsv``'s two steps, the same coefficients
    as :func:`interpolating_spline`."""

    def __init__(self, x: np.ndarray, k: int) -> None:
        x = np.asarray(x, float)
        if (x[1:] <= x[:-1]).any():
            raise ValueError("Expect x to be a 1D strictly increasing sequence.")
        self.k = k
        self.n = len(x)
        self._x = x
        if _COLOC is None or _gbtrf is None or k < 2 or self.n <= k:  # pragma: no cover - another SciPy
            self._lu = None
            return
        self.t = _not_a_knot(x, k)
        nt = self.t.size - k - 1
        ab = np.zeros((3 * k + 1, nt), dtype=np.float64, order="F")
        _COLOC(x, self.t, k, ab.T, 0)
        self._lu, self._piv, info = _gbtrf(ab, k, k, overwrite_ab=True)
        if info != 0:
            raise np.linalg.LinAlgError(f"collocation matrix is singular (LAPACK gbtrf info {info})")

    def spline(self, y: np.ndarray) -> BSpline:
        """The interpolating spline through data y (n, …) at the sites."""
        y = np.asarray(y, float)
        if self._lu is None:  # pragma: no cover - another SciPy
            return make_interp_spline(self._x, y, k=self.k)
        rhs = np.array(y.reshape(self.n, -1), dtype=np.float64)  # a copy: gbtrs overwrites it
        c, info = _gbtrs(self._lu, self.k, self.k, rhs, self._piv, overwrite_b=True)
        if info != 0:  # pragma: no cover - only for invalid arguments
            raise np.linalg.LinAlgError(f"LAPACK gbtrs info {info}")
        return BSpline.construct_fast(self.t, np.ascontiguousarray(c.reshape((self.n,) + y.shape[1:])), self.k)


class UniformPieces:
    """An interpolating spline (:func:`interpolating_spline`, odd degree k, not-a-knot) on uniformly
    spaced sites x (n,), evaluated at sorted points by SciPy's piecewise-polynomial evaluator
    (Horner's rule per point instead of a de Boor recursion: a fraction of its cost for the
    thousands of points a tool path evaluates its splines at; the same values to rounding).

    The knot spans away from the ends, where every B-spline's knots are uniform, share one basis
    matrix (the cardinal B-splines' Taylor coefficients): their polynomials (power form,
    ``PPoly``'s layout) are one matrix product of the coefficients' windows. Points in the few
    spans near the ends are evaluated as usual."""

    def __init__(self, spl: BSpline, x: np.ndarray) -> None:
        k = spl.k
        n = len(x)
        k2 = (k + 1) // 2
        self.spl = spl
        c0 = _tc(spl)[1]
        c = c0.reshape(len(c0), -1)
        self.shape = c0.shape[1:]
        # knot span s (of the distinct knots x[0], x[k2], …, x[n-1-k2], x[-1]) holds coefficients
        # s … s + k; spans lo … hi have uniform knots all round, span s ≥ 1 starts at x[s + k2 − 1]
        lo, hi = k + 1, n - 2 * k - 2
        self.ok = _PPOLY_EVALUATE is not None and k % 2 == 1 and hi - lo >= 2
        if not self.ok:
            return
        h = (x[-1] - x[0]) / (n - 1)
        self.breaks = np.ascontiguousarray(x[lo + k2 - 1 : hi + k2 + 1])
        w = np.empty((hi - lo + 1, c.shape[1], k + 1))
        for a in range(k + 1):
            w[:, :, a] = c[lo + a : hi + a + 1]
        # (spans·columns, powers of x − span start), highest power first
        taylor = w.reshape(-1, k + 1) @ (_cardinal_taylor(k) * h ** -np.arange(k + 1.0))[:, ::-1]
        self.coef = np.ascontiguousarray(taylor.reshape(hi - lo + 1, c.shape[1], k + 1).transpose(2, 0, 1))

    def __call__(self, xp: np.ndarray, nu: int = 0) -> np.ndarray:
        """The spline's ``nu``-th derivative at points xp (K,) (sorted: else as usual)."""
        if not self.ok or not bool((xp[1:] >= xp[:-1]).all()):
            return _ev(self.spl, xp, nu)
        xp = np.ascontiguousarray(xp, dtype=np.float64)
        a, b = np.searchsorted(xp, self.breaks[[0, -1]])
        out = np.empty((len(xp), self.coef.shape[2]))
        _PPOLY_EVALUATE(self.coef, self.breaks, xp[a:b], nu, True, out[a:b])
        if a:
            out[:a] = _ev(self.spl, xp[:a], nu).reshape(a, -1)
        if b < len(xp):
            out[b:] = _ev(self.spl, xp[b:], nu).reshape(len(xp) - b, -1)
        return out.reshape((len(xp),) + self.shape)


_TAYLOR: dict[int, np.ndarray] = {}


def _cardinal_taylor(k: int) -> np.ndarray:
    """(k + 1, k + 1): row a, column p: the p-th Taylor coefficient at the span start, in the span's
    unit coordinate, of the a-th of the k + 1 B-splines of degree k on the integer knots
    0 … 2k + 1 that are non-zero on the span [k, k + 1]."""
    if k not in _TAYLOR:
        unit = BSpline.construct_fast(np.arange(2.0 * k + 2.0), np.eye(k + 1), k)
        fact = np.cumprod(np.concatenate(([1.0], np.arange(1.0, k + 1))))
        _TAYLOR[k] = np.stack([unit(np.array([float(k)]), p)[0] / fact[p] for p in range(k + 1)], axis=1)
    return _TAYLOR[k]


def grid_values(spl: BSpline, x: np.ndarray, per: int, nu: int, grid: np.ndarray) -> np.ndarray:
    """The ``nu``-th derivative (len(grid), …) of an interpolating spline (:func:`interpolating_spline`)
    of odd degree k through sites x (n,), uniformly spaced but for the last, at points ``grid``
    of which ``grid[per·i + r]`` lies at the fraction r/per of site interval i (i ≤ n − 2).

    Away from the ends (where the knots of every B-spline in the span are uniform) the B-splines
    at those fractions of a span are the same in every span: each value is a weighted sum of
    k + 1 consecutive coefficients, one small matrix product for all instead of a de Boor
    evaluation per point (the same values to rounding); the points near the ends are evaluated
    as usual."""
    n, k = len(x), spl.k
    c0 = _tc(spl)[1]
    c = c0.reshape(len(c0), -1)
    k2 = (k + 1) // 2
    lo, hi = 2 * k + 1 - k2, n - 2 - k - k2  # site intervals whose B-splines have uniform knots
    if k % 2 == 0 or hi - lo < 4:
        return _ev(spl, grid, nu)
    h = (x[n - 2] - x[0]) / (n - 2)
    w = _cardinal_weights(k, per, nu) / h**nu  # (per, k + 1)
    # site interval i is knot span i + k2; its B-splines are those of the coefficients i + k2 − k …
    m = hi - lo + 1
    j0 = lo + k2 - k
    windows = np.empty((m, c.shape[1], k + 1))
    for a in range(k + 1):
        windows[:, :, a] = c[j0 + a : j0 + a + m]
    mid = (windows.reshape(-1, k + 1) @ w.T).reshape(m, c.shape[1], per).transpose(0, 2, 1)
    out = np.empty((len(grid), c.shape[1]))
    a, b = per * lo, per * (hi + 1)
    out[a:b] = mid.reshape(-1, c.shape[1])
    out[:a] = _ev(spl, grid[:a], nu).reshape(a, -1)
    out[b:] = _ev(spl, grid[b:], nu).reshape(len(grid) - b, -1)
    return out.reshape((len(grid),) + c0.shape[1:])


_CARDINAL: dict[tuple[int, int, int], np.ndarray] = {}


def _cardinal_weights(k: int, per: int, nu: int) -> np.ndarray:
    """(per, k + 1): the ``nu``-th derivatives of the k + 1 B-splines of degree k on the integer
    knots 0 … 2k + 1 that are non-zero on the span [k, k + 1], at k + r/per (r = 0 … per − 1)."""
    key = (k, per, nu)
    if key not in _CARDINAL:
        unit = BSpline.construct_fast(np.arange(2.0 * k + 2.0), np.eye(k + 1), k)
        _CARDINAL[key] = np.ascontiguousarray(unit(k + np.arange(per) / per, nu))
    return _CARDINAL[key]


def _not_a_knot(x: np.ndarray, k: int) -> np.ndarray:
    """The knots of SciPy's not-a-knot interpolation of degree k through sites x
    (``scipy.interpolate._bsplines._not_a_knot``: the same values, without its ``np.r_``):
    k + 1 copies of each end, the interior sites between (odd k: all but k2 = (k+1)/2 at each
    end; even k: the midpoints of the sites but k/2 at each end)."""
    if k % 2 == 1:
        k2 = (k + 1) // 2
        inner = x[k2:-k2]
    else:
        k2 = k // 2
        inner = ((x[1:] + x[:-1]) / 2)[k2:-k2]
    return np.concatenate((np.full(k + 1, x[0]), inner, np.full(k + 1, x[-1])))


def _scipy_interp_internals():
    try:
        from scipy.interpolate import _dierckx
        from scipy.linalg.lapack import dgbtrf, dgbtrs

        return _dierckx._coloc, dgbtrf, dgbtrs
    except (ImportError, AttributeError):  # pragma: no cover - another SciPy
        return None, None, None


_COLOC, _gbtrf, _gbtrs = _scipy_interp_internals()
try:
    from scipy.interpolate._dierckx import evaluate_spline as _EVALUATE
    from scipy.interpolate._ppoly import evaluate as _PPOLY_EVALUATE
except ImportError:  # pragma: no cover - another SciPy
    _EVALUATE = _PPOLY_EVALUATE = None


def _tc(spl: BSpline) -> tuple[np.ndarray, np.ndarray]:
    """(knots, coefficients) of a SciPy B-spline as it stores them: its ``t`` and ``c``
    properties pass them through the array-API layer on every access (~5 µs each)."""
    t, c = getattr(spl, "_t", None), getattr(spl, "_c", None)
    return (spl.t, spl.c) if t is None or c is None else (t, c)


def _ev(spl: BSpline, x: np.ndarray, nu: int = 0) -> np.ndarray:
    """spl(x, nu) (points x (K,) or a float) by SciPy's own evaluator without
    ``BSpline.__call__``'s per-call argument handling (the same values): some twenty calls a
    tool path, and the path's users evaluate it many times."""
    t, c = _tc(spl)
    if _EVALUATE is None or not c.flags.c_contiguous:
        return spl(x, nu)
    xa = np.asarray(x, dtype=np.float64)
    out = _EVALUATE(t, c.reshape(len(c), -1), spl.k, np.ascontiguousarray(xa.reshape(-1)), nu, bool(spl.extrapolate))
    return out.reshape(xa.shape + c.shape[1:])


def _columns(spl: BSpline, first: int, stop: int) -> BSpline:
    """The spline of columns ``first:stop`` of a spline of vectors (contiguous coefficients)."""
    t, c = _tc(spl)
    return BSpline.construct_fast(t, np.ascontiguousarray(c[:, first:stop]), spl.k, extrapolate=spl.extrapolate)


def _linspace(start: float, stop: float, num: int) -> np.ndarray:
    """``np.linspace(start, stop, num)`` for floats (the same arithmetic: arange·step + start, the
    last point exactly ``stop``) without its argument handling, which costs more than the
    arithmetic at a tool path's sizes (several a path)."""
    y = np.arange(num, dtype=np.float64)
    if num > 1:
        step = (stop - start) / (num - 1)
        if step == 0:
            y *= 0.0
        else:
            y *= step
    y += start
    if num > 1:
        y[-1] = stop
    return y


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products (n,) of 3-vectors a, b (n, 3): ``np.sum(a * b, axis=1)``'s
    arithmetic (the three products summed in order, bit-identical), as column sums, which cost a
    quarter of a reduction along a short axis."""
    p = a * b
    return p[:, 0] + p[:, 1] + p[:, 2]


def _norm3(v: np.ndarray) -> np.ndarray:
    """Row norms (n,) of 3-vectors v (n, 3), bit-identical to :func:`~layla_planner.transforms.row_norms`."""
    return np.sqrt(_dot3(v, v))


def _unit(v: np.ndarray) -> np.ndarray:
    if v.ndim == 2 and v.shape[1] == 3:
        return v / _norm3(v)[:, None]
    return v / row_norms(v, keepdims=True)


def arc_length_table(spline: BSpline, u_end: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense table (u, s) of arc length s(u) of a parametric curve on [0, u_end]."""
    n = int(max(np.ceil(u_end / spacing) * 4, 16)) | 1
    u = np.linspace(0.0, u_end, n)
    speed = np.linalg.norm(spline(u, 1), axis=1)
    return u, cumulative_trapezoid(speed, u[1] - u[0])


def cumulative_trapezoid(f: np.ndarray, h: float) -> np.ndarray:
    """Running integral (n, …) of samples f (n, …) on a uniform grid of step h, from 0."""
    out = np.empty_like(f)
    out[0] = 0.0
    np.cumsum(0.5 * h * (f[1:] + f[:-1]), axis=0, out=out[1:])
    return out


def cumulative_simpson(f: np.ndarray, h: float) -> np.ndarray:
    """Running integral (n,) from 0 of samples f (n ≥ 3,) on a uniform grid of step h by
    Simpson's rule per interval: the arithmetic of ``scipy.integrate.cumulative_simpson(f,
    dx=h, initial=0)`` (Cartwright's formula, each interval from the parabola through it and a
    neighbour), without its per-call validation (two calls per tool path)."""

    def halves(y: np.ndarray) -> np.ndarray:
        return h / 3 * (5 * y[:-2] / 4 + 2 * y[1:-1] - y[2:] / 4)

    h1 = halves(f)
    h2 = halves(f[::-1])[::-1]
    sub = np.empty(len(f) - 1)
    sub[:-1:2] = h1[::2]
    sub[1::2] = h2[::2]
    sub[-1] = h2[-1]
    out = np.empty(len(f))
    out[0] = 0.0
    np.cumsum(sub, out=out[1:])
    return out


def hermite_inverse(s: np.ndarray, u: np.ndarray, speed: np.ndarray, s_at: np.ndarray) -> np.ndarray:
    """u at arc lengths ``s_at`` (K,) from a table s(u) (n,) increasing at parameters u (n,) with
    the speeds ds/du (n,) there: piecewise cubic Hermite interpolation (slopes du/ds = 1/speed),
    fourth-order accurate as a cubic spline through the table, without its banded solve.
    Beyond the table the end cubics are continued."""
    i = np.searchsorted(s, s_at, side="right") - 1
    np.clip(i, 0, len(s) - 2, out=i)
    s0, u0 = s[i], u[i]
    h = s[i + 1] - s0
    t = (s_at - s0) / h
    t2 = t * t
    # u = u0 + (3t² − 2t³) Δu + (t³ − 2t² + t) h m0 + (t³ − t²) h m1
    return (
        u0
        + t2 * (3.0 - 2.0 * t) * (u[i + 1] - u0)
        + (t * (t2 - 2.0 * t + 1.0)) * (h / speed[i])
        + (t2 * (t - 1.0)) * (h / speed[i + 1])
    )


def _smoothstep5(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def closest_parameters(spl: BSpline, p: np.ndarray, u0: np.ndarray, steps: int = 8) -> np.ndarray:
    """Parameters u (K,) (near u0 (K,), may lie beyond the spline's ends) of the curve points
    closest to points p (K, 3): Newton on |c(u) − p|², every point at once (one spline call per
    derivative and step for all); a point stops where its step falls below 1e-12 or the
    distance's second derivative is not positive."""
    u = np.array(u0, float)
    active = np.ones(len(u), bool)
    for _ in range(steps):
        r = _ev(spl, u) - p
        d1, d2 = _ev(spl, u, 1), _ev(spl, u, 2)
        den = _dot3(d1, d1) + _dot3(r, d2)
        active &= den > 0.0
        step = _dot3(r, d1) / np.where(active, den, 1.0)
        step[~active] = 0.0
        u -= step
        active &= np.abs(step) >= 1e-12
        if not active.any():
            break
    return u


def _shifted(spl: BSpline, u0: float) -> BSpline:
    """The same curve with its parameter shifted by −u0 (c̃(u) = c(u + u0))."""
    t, c = _tc(spl)
    return BSpline.construct_fast(t - u0, c, spl.k, extrapolate=True)


def _smoothstep7(x: np.ndarray) -> np.ndarray:
    """0 → 1 on [0, 1] with zero first to third derivatives at both ends (C³ blends)."""
    x = np.minimum(np.maximum(x, 0.0), 1.0)  # np.clip's values without its argument handling
    return x**4 * (35.0 + x * (-84.0 + x * (70.0 - 20.0 * x)))


def _end_derivatives(spl: BSpline, u_end: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The derivatives c, c′, c″, c‴ of a spline c(u) at u = 0 and u = u_end, each with respect to
    the parameter running outwards (−u at 0, +u at u_end): what :func:`_taylor_extension`
    continues (one spline call per derivative for both ends)."""
    d = [_ev(spl, np.array([0.0, u_end]), nu) for nu in range(4)]
    return [v[0] * (-1.0) ** nu for nu, v in enumerate(d)], [v[1] for v in d]


def _taylor_extension(
    d: list[np.ndarray], delta: np.ndarray, fade: float, kappa_keep: float | None = None
) -> np.ndarray:
    """c(u_end + sign·δ) continued beyond an end of a spline c(u) by its third-order Taylor
    polynomial, the cubic term fading out over fade/3 (C³ at the join and wherever a blend ends,
    no wild higher-order terms). ``d``: c and its first three derivatives at the end with respect
    to the outward parameter (:func:`_end_derivatives`).

    When ``kappa_keep`` is given and the end curvature is sharper (an end artefact of the fit), the
    quadratic term relaxes C³-smoothly to that curvature over ``fade``.
    """
    x = delta / fade
    # the cubic term (the end's rate of change of curvature) fades out within a third of the
    # fade: continued longer it would build up curvature; S7 keeps c‴ continuous at both ends
    w3 = 1.0 - _smoothstep7(3.0 * x)
    g2 = np.ones_like(delta)
    if kappa_keep is not None:
        sp = float(np.linalg.norm(d[1]))
        kappa = np.linalg.norm(cross(d[1], d[2])) / max(sp, 1e-12) ** 3
        if kappa > kappa_keep:
            g2 = 1.0 - (1.0 - kappa_keep / kappa) * _smoothstep7(x)
    D = delta[:, None]
    return d[0] + D * d[1] + 0.5 * D * D * d[2] * g2[:, None] + D**3 / 6.0 * d[3] * w3[:, None]


def lift_profile(ext_len: float, lift_angle: float, lift_len: float, lift_height: float) -> tuple[float, float]:
    """(slope, ramp) of the lift: the height above the mold rises with slope tan(angle)·S(x/ramp)
    (S the quintic smoothstep, x the fraction of the lift) so that it reaches ``lift_height`` at
    the end of the lift; the angle is raised when the lift is too short for that at ``lift_angle``.
    Returns the final slope (tan of the angle actually used) and the ramp fraction."""
    slope = float(np.tan(lift_angle))
    if lift_len <= 0.0:
        return slope, 1.0
    need = lift_height / lift_len  # mean slope needed: slope · (1 − ramp/2)
    ramp = 2.0 * (1.0 - need / max(slope, 1e-12))
    if ramp < 0.4:
        ramp = 0.4
        slope = max(slope, need / (1.0 - 0.5 * ramp))
    return slope, min(ramp, 1.0)


def lift_height_at(sigma: np.ndarray, slope: float, ramp_len: float) -> np.ndarray:
    """Height (m) above the mold at distance σ (m, ≥ 0) into the lift: ∫ slope·S(σ/ramp_len).
    Zero with its first three derivatives at σ = 0 (C³ join with the extension)."""
    x = np.minimum(np.maximum(sigma / ramp_len, 0.0), 1.0)
    # ∫₀^x S = x⁴ (2.5 − 3x + x²)
    inside = ramp_len * x**4 * (2.5 + x * (-3.0 + x))
    return slope * np.where(sigma <= ramp_len, inside, 0.5 * ramp_len + (sigma - ramp_len))


def build_tool_path(
    fit: CourseFit,
    normals: np.ndarray | None = None,
    extension_length: float = 0.030,
    lift_angle: float = np.radians(10.0),
    lift_length: float = 0.070,
    spacing: float = SAMPLE_SPACING,
    *,
    surface=None,
    offset: float = 0.0,
    lift_height: float = 0.010,
    cover=None,
) -> ToolPath:
    """Build the arc-length tool path of a course from its centerline fit.

    The course is continued beyond both ends (third-order Taylor continuation of the fit, C³),
    and the whole curve, deposit and continuations, is laid on the mold: with a ``surface``
    (:class:`~layla_planner.surface.HeightField`, courses ``offset`` m above it) every point is
    its closest point on the surface and the normal is the surface normal there. Without one the
    curve is taken as it is and the normal is the given per-waypoint ``normals`` (smoothed, and
    continued like the curve) or the laminate +z. The *extension* (``extension_length``) stays
    on the mold; on the *lift* (``lift_length``) the tool rises along the normal, the height
    growing C³-smoothly from 0 to ``lift_height`` (m) at a slope of ``lift_angle`` (rad, raised
    if needed), keeping its attitude to the mold (it glides, it does not pitch).

    Args:
        fit: the smoothed centerline.
        normals: optional per-waypoint surface normals (N, 3) for the *given* waypoints.
        spacing: arc-length spacing of the samples the final spline interpolates, m.
        cover: the mold's height field, whose data cover (:meth:`~layla_planner.surface.HeightField.covered`)
            where it is known (None: nothing is known of it). Where the foot runs beyond that
            area the tool rises by :func:`unknown_allowance` on top of the lift (see
            :data:`UNKNOWN_CURVATURE_FACTOR`).
    """
    # the deposit runs between the points of the curve closest to the first and last waypoint
    # (a smoothing fit's ends may sit a little along the curve from them)
    spl0 = fit.spline
    u_lo, u_hi = closest_parameters(spl0, fit.points[[0, -1]], np.array([0.0, float(fit.u[-1])]))
    spl = _shifted(spl0, u_lo)
    U = u_hi - u_lo
    la = extension_length + lift_length
    # the centerline on a uniform u grid, continued by ~la (+10 %) beyond both ends
    end_a, end_b = _end_derivatives(spl, U)
    sp0 = float(np.linalg.norm(end_a[1]))
    sp1 = float(np.linalg.norm(end_b[1]))
    ua, ub = 1.1 * la / max(sp0, 1e-9), 1.1 * la / max(sp1, 1e-9)
    # 0.5 mm without a surface: the flat reference courses keep their speed ripple ≤ 2e-7; on a
    # surface 1 mm (each closest point costs; the ripple is still ≪ the ±0.5 % bar)
    du = (0.25 if surface is None else 0.5) * spacing
    n_in = int(max(np.ceil(U / du), 4))
    u_in = _linspace(0.0, U, n_in + 1)
    d_a = np.arange(int(np.ceil(ua / (U / n_in))), 0, -1) * (U / n_in)
    d_b = np.arange(1, int(np.ceil(ub / (U / n_in))) + 1) * (U / n_in)
    fade = max(extension_length, 1e-3)
    c_a = _taylor_extension(end_a, d_a, fade / max(sp0, 1e-9), KAPPA_KEEP)
    c_b = _taylor_extension(end_b, d_b, fade / max(sp1, 1e-9), KAPPA_KEEP)
    uu = np.concatenate((-d_a, u_in, U + d_b))
    c_all = np.concatenate((c_a, _ev(spl, u_in), c_b))
    if surface is not None:
        # closest points at every 4th sample; between them the (smooth, small) displacement
        # from the curve and the normal are interpolated (a quintic through 2 mm samples)
        sub = np.unique(np.concatenate((np.arange(0, len(uu), 4), [len(uu) - 1])))
        foot_s, n_s_sub = surface.project(c_all[sub], offset)
        both = grid_values(
            interpolating_spline(uu[sub], np.hstack((foot_s - c_all[sub], n_s_sub)), 5), uu[sub], 4, 0, uu
        )
        foot, n_all = c_all + both[:, :3], both[:, 3:]
    else:
        foot = c_all
        if normals is not None:
            nrm = _unit(np.asarray(normals, float)[fit.kept])
            # ≤ 0.6° from the given normals at the waypoints
            nspl, _, _ = penalised_fit(fit.u - u_lo, nrm, 0.01, normal_distance=False, length_guard=False)
            n_a, n_b = _end_derivatives(nspl, U)
            n_all = np.concatenate(
                (_taylor_extension(n_a, d_a, fade), _ev(nspl, u_in), _taylor_extension(n_b, d_b, fade))
            )
            n_all = _unit(n_all)
        else:
            n_all = np.broadcast_to(np.array([0.0, 0.0, 1.0]), foot.shape)
    n_unit = _unit(np.asarray(n_all, float))
    # arc length of the foot (the tow's path on the mold), 0 at the first waypoint; the foot and
    # the normal interpolated together (one banded solve, the columns are independent)
    coloc = Collocation(uu, 5)  # the foot's and the TCP's splines: the same sites
    fn_spl = coloc.spline(np.hstack((foot, n_unit)))
    foot_spl, nrm_spl = _columns(fn_spl, 0, 3), _columns(fn_spl, 3, 6)  # the foot's columns, the normal's
    fine = _linspace(uu[0], uu[-1], 4 * len(uu) + 1)
    foot_pp = UniformPieces(foot_spl, uu)  # the foot's spline evaluated at thousands of points
    sig_f = cumulative_simpson(_norm3(foot_pp(fine, 1)), fine[1] - fine[0])
    sig = np.interp(uu, fine, sig_f)
    sig -= np.interp(0.0, fine, sig_f)
    L = float(np.interp(U, uu, sig))
    slope, ramp = lift_profile(extension_length, lift_angle, lift_length, lift_height)
    past = np.maximum(-sig, sig - L)  # how far the foot is beyond the course's end
    h = lift_height_at(np.maximum(past - extension_length, 0.0), slope, max(ramp * lift_length, 1e-6))
    extra = np.zeros_like(h)
    if cover is not None and getattr(cover, "cover", None) is not None:
        u_dep = _linspace(0.0, U, 200)
        d1f, d2f = foot_pp(u_dep, 1), foot_pp(u_dep, 2)
        nd = _ev(nrm_spl, u_dep)
        kn = np.abs(_dot3(d2f, _unit(nd))) / np.maximum(_dot3(d1f, d1f), 1e-18)
        kappa = max(UNKNOWN_CURVATURE_MIN, UNKNOWN_CURVATURE_FACTOR * float(kn.max()))
        extra = unknown_allowance(past, sig, L, cover.covered(foot[:, :2]), kappa)
        h = h + extra
    tcp = foot + h[:, None] * n_unit
    # TCP arc length (= foot arc length on the deposit and the extensions, where h = 0)
    p_spl = coloc.spline(tcp)
    p_pp = UniformPieces(p_spl, uu)
    speed_f = _norm3(p_pp(fine, 1))  # ds/du on the fine grid
    s_f = cumulative_simpson(speed_f, fine[1] - fine[0])
    s_f -= np.interp(0.0, fine, s_f)
    # the path ends where the foot is `la` beyond the course ends
    u_start = float(np.interp(-la, sig, uu))
    u_end = float(np.interp(L + la, sig, uu))
    s_start = float(np.interp(u_start, fine, s_f))
    s_end = float(np.interp(u_end, fine, s_f))
    n_dep = int(max(np.ceil(L / spacing), 2))
    n_app = int(max(np.ceil(-s_start / spacing), 2))
    n_ret = int(max(np.ceil((s_end - L) / spacing), 2))
    s_all = np.concatenate(
        (
            _linspace(s_start, 0.0, n_app + 1)[:-1],
            _linspace(0.0, L, n_dep + 1),
            _linspace(L, s_end, n_ret + 1)[1:],
        )
    )
    # 4× denser around where the lifts begin: the height's 4th derivative jumps there, and the
    # interpolant's ringing (∝ spacing⁴) would otherwise lift the roller off the mold by ~10 nm
    w = JOIN_WINDOW
    dense = np.concatenate(
        [np.arange(c - w, c + w + 1e-12, spacing / 4) for c in (-extension_length, L + extension_length)]
    )
    dense = dense[(dense > s_start) & (dense < s_end)]
    s_all = np.sort(np.concatenate((s_all, dense)))  # equal ones go with the near-equal ones:
    s_all = s_all[np.concatenate(([True], np.diff(s_all) > 0.1 * spacing / 4))]
    # u(s) by cubic Hermite interpolation of the dense table, with its slopes du/ds = 1/|p′(u)|:
    # linear interpolation would leave ~10 nm errors whose slope shows as a 1e-5 ripple of the
    # laydown speed (a cubic spline through the table, as accurate, costs a banded solve)
    u_s = hermite_inverse(s_f, fine, speed_f, s_all)
    u_s[np.argmin(np.abs(s_all))] = 0.0
    u_s[np.argmin(np.abs(s_all - L))] = U
    p_s = p_pp(u_s)
    head = _unit(foot_pp(u_s, 1))  # travel direction of the foot: the tool keeps its attitude on the lift
    n_s = _ev(nrm_spl, u_s)
    if surface is None and normals is not None:
        # the file's normals are the mold's: the roller axis follows them and the heading is made
        # ⊥ to them. The fit smooths the curve's heights within its tolerance (at a 80 mm crest
        # 0.15–0.45 mm, a tangent 1.9° off the mold's), so the normal made ⊥ the curve's tangent
        # tilted the roller by as much; the tool now pitches that little against the path instead
        n_s = _unit(n_s)
        head = _unit(head - _dot3(head, n_s)[:, None] * n_s)
    else:  # on a surface the heading is its tangent: the normal made ⊥ it (rounding only)
        n_s = _unit(n_s - _dot3(n_s, head)[:, None] * head)
    curve = interpolating_spline(s_all, np.concatenate((p_s, head, n_s), axis=1), 5)
    h_end = float(lift_height_at(np.array([lift_length]), slope, max(ramp * lift_length, 1e-6))[0])
    ends = [float(np.interp(u, uu, extra)) for u in (u_start, u_end)]
    return ToolPath(curve, float(s_all[0]), float(s_all[-1]), L, fit, h_end, max(ends))


def unknown_allowance(
    past: np.ndarray, sig: np.ndarray, length: float, covered: np.ndarray, kappa: float
) -> np.ndarray:
    """Height (m) the tool rises by beyond the area where the mold is known, at the samples of a
    tool path's foot: ``past`` (n,) how far (m) each is beyond the course's end, ``sig`` (n,)
    its arc length (0 … ``length`` on the deposit, increasing), ``covered`` (n,) whether it lies
    in the area. At an end whose foot leaves the area, the data end about
    :data:`~layla_planner.surface.COVER_RADIUS` R before (the area is the data grown by R): from
    there (the last covered sample before the exit, less R; not before the course's end), at a
    distance D beyond: ½κD̃² with D̃ = ∫₀ᴰ S(x/onset) dx (S the quintic smoothstep: zero with its
    first three derivatives at D = 0, a C³ join), the deviation from its tangent of a mold
    bending at κ (1/m). Within R the roller leaves the fit's surface by up to ½κR² (≈ 1–3 mm):
    a mold bending up as much is that much higher there (the 30 mm extension past a course at
    the part's edge ends where the area does)."""
    from .surface import COVER_RADIUS

    extra = np.zeros_like(past)
    for side in (sig < 0.0, sig > length):
        idx = np.flatnonzero(side)
        if not len(idx):
            continue
        order = idx[np.argsort(past[idx])]  # from the course end outwards
        out = np.flatnonzero(~covered[order])
        if not len(out):
            continue
        k = int(out[0])
        start = max((float(past[order[k - 1]]) if k > 0 else 0.0) - COVER_RADIUS, 0.0)
        d = lift_height_at(np.maximum(past[idx] - start, 0.0), 1.0, UNKNOWN_ONSET)
        extra[idx] = 0.5 * kappa * d * d
    return extra


def tcp_frames(path: ToolPath, s: np.ndarray) -> np.ndarray:
    """TCP frames (K, 4, 4) in the laminate frame at arc lengths s (K,).

    x = −heading (the tangent on the course), z = −surface normal made ⊥ x, y = z × x.
    """
    s = np.asarray(s, float)
    c = _ev(path.curve, s)
    p = c[:, :3]
    h = _unit(c[:, 3:6])
    n = c[:, 6:9]
    n = _unit(n - _dot3(n, h)[:, None] * h)
    T = np.zeros((len(s), 4, 4))
    T[:, :3, 0] = -h
    T[:, :3, 2] = -n
    T[:, :3, 1] = cross(n, h)  # (−n) × (−h)
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


def curvature(path: ToolPath, s: np.ndarray) -> np.ndarray:
    """Curvature |p''(s)| (1/m) of the tool path (arc-length parameterised)."""
    return np.linalg.norm(path.position(s, 2), axis=1)
