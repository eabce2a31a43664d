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
        return self.columns(0, 3)(s, nu)

    def heading(self, s: np.ndarray) -> np.ndarray:
        """Travel direction h(s), (K, 3), not normalised."""
        return self.columns(3, 6)(s)

    def normal(self, s: np.ndarray) -> np.ndarray:
        """Surface normal n(s), (K, 3), not normalised."""
        return self.columns(6, 9)(s)

    def columns(self, first: int, stop: int) -> BSpline:
        """The spline of columns ``first:stop`` of :attr:`curve` (the same values, evaluated
        without the other columns)."""
        c = self.curve
        return BSpline.construct_fast(c.t, c.c[:, first:stop], c.k, extrapolate=c.extrapolate)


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
    if np.any(x[1:] <= x[:-1]):
        raise ValueError("Expect x to be a 1D strictly increasing sequence.")
    t = _not_a_knot(x, k)
    nt = t.size - k - 1
    ab = np.zeros((3 * k + 1, nt), dtype=np.float64, order="F")
    _COLOC(x, t, k, ab.T, 0)
    rhs = np.array(y.reshape(len(x), -1), dtype=np.float64)  # a copy: gbsv overwrites it
    _, _, c, info = _gbsv(k, k, ab, rhs, overwrite_ab=True, overwrite_b=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"collocation matrix is singular (LAPACK gbsv info {info})")
    return BSpline.construct_fast(t, np.ascontiguousarray(c.reshape((nt,) + y.shape[1:])), k)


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
        from scipy.linalg.lapack import dgbsv

        return _dierckx._coloc, dgbsv
    except (ImportError, AttributeError):  # pragma: no cover - another SciPy
        return None, None


_COLOC, _gbsv = _scipy_interp_internals()


def _unit(v: np.ndarray) -> np.ndarray:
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


def _smoothstep5(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def closest_parameter(spl: BSpline, p: np.ndarray, u0: float, steps: int = 8) -> float:
    """Parameter u (near u0, may lie beyond the spline's ends) of the curve point closest to p."""
    u = float(u0)
    for _ in range(steps):
        r = spl(u) - p
        d1, d2 = spl(u, 1), spl(u, 2)
        den = float(d1 @ d1 + r @ d2)
        if den <= 0.0:
            break
        step = float(r @ d1) / den
        u -= step
        if abs(step) < 1e-12:
            break
    return u


def _shifted(spl: BSpline, u0: float) -> BSpline:
    """The same curve with its parameter shifted by −u0 (c̃(u) = c(u + u0))."""
    return BSpline(spl.t - u0, spl.c, spl.k, extrapolate=True)


def _smoothstep7(x: np.ndarray) -> np.ndarray:
    """0 → 1 on [0, 1] with zero first to third derivatives at both ends (C³ blends)."""
    x = np.clip(x, 0.0, 1.0)
    return x**4 * (35.0 + x * (-84.0 + x * (70.0 - 20.0 * x)))


def _taylor_extension(
    spl: BSpline, u_end: float, sign: float, delta: np.ndarray, fade: float, kappa_keep: float | None = None
) -> np.ndarray:
    """c(u_end + sign·δ) continued beyond an end of the spline c(u) by its third-order Taylor
    polynomial, the cubic term fading out over fade/3 (C³ at the join and wherever a blend ends,
    no wild higher-order terms).

    When ``kappa_keep`` is given and the end curvature is sharper (an end artefact of the fit), the
    quadratic term relaxes C³-smoothly to that curvature over ``fade``.
    """
    d = [spl(u_end, nu) * sign**nu for nu in range(4)]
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
    x = np.clip(sigma / ramp_len, 0.0, 1.0)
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
    u_lo = closest_parameter(spl0, fit.points[0], 0.0)
    u_hi = closest_parameter(spl0, fit.points[-1], float(fit.u[-1]))
    spl = _shifted(spl0, u_lo)
    U = u_hi - u_lo
    la = extension_length + lift_length
    # the centerline on a uniform u grid, continued by ~la (+10 %) beyond both ends
    sp0 = float(np.linalg.norm(spl(0.0, 1)))
    sp1 = float(np.linalg.norm(spl(U, 1)))
    ua, ub = 1.1 * la / max(sp0, 1e-9), 1.1 * la / max(sp1, 1e-9)
    # 0.5 mm without a surface: the flat reference courses keep their speed ripple ≤ 2e-7; on a
    # surface 1 mm (each closest point costs; the ripple is still ≪ the ±0.5 % bar)
    du = (0.25 if surface is None else 0.5) * spacing
    n_in = int(max(np.ceil(U / du), 4))
    u_in = np.linspace(0.0, U, n_in + 1)
    d_a = np.arange(int(np.ceil(ua / (U / n_in))), 0, -1) * (U / n_in)
    d_b = np.arange(1, int(np.ceil(ub / (U / n_in))) + 1) * (U / n_in)
    fade = max(extension_length, 1e-3)
    c_a = _taylor_extension(spl, 0.0, -1.0, d_a, fade / max(sp0, 1e-9), KAPPA_KEEP)
    c_b = _taylor_extension(spl, U, 1.0, d_b, fade / max(sp1, 1e-9), KAPPA_KEEP)
    uu = np.concatenate((-d_a, u_in, U + d_b))
    c_all = np.concatenate((c_a, spl(u_in), c_b))
    if surface is not None:
        # closest points at every 4th sample; between them the (smooth, small) displacement
        # from the curve and the normal are interpolated (a quintic through 2 mm samples)
        sub = np.unique(np.concatenate((np.arange(0, len(uu), 4), [len(uu) - 1])))
        foot_s, n_s_sub = surface.project(c_all[sub], offset)
        both = interpolating_spline(uu[sub], np.hstack((foot_s - c_all[sub], n_s_sub)), 5)(uu)
        foot, n_all = c_all + both[:, :3], both[:, 3:]
    else:
        foot = c_all
        if normals is not None:
            nrm = _unit(np.asarray(normals, float)[fit.kept])
            # ≤ 0.6° from the given normals at the waypoints
            nspl, _, _ = penalised_fit(fit.u - u_lo, nrm, 0.01, normal_distance=False, length_guard=False)
            n_all = np.concatenate(
                (_taylor_extension(nspl, 0.0, -1.0, d_a, fade), nspl(u_in), _taylor_extension(nspl, U, 1.0, d_b, fade))
            )
            n_all = _unit(n_all)
        else:
            n_all = np.broadcast_to(np.array([0.0, 0.0, 1.0]), foot.shape)
    n_unit = _unit(np.asarray(n_all, float))
    # arc length of the foot (the tow's path on the mold), 0 at the first waypoint; the foot and
    # the normal interpolated together (one banded solve, the columns are independent)
    fn_spl = interpolating_spline(uu, np.hstack((foot, n_unit)), 5)
    fine = np.linspace(uu[0], uu[-1], 4 * len(uu) + 1)
    foot_spl = BSpline.construct_fast(fn_spl.t, fn_spl.c[:, :3], fn_spl.k)  # the foot's columns only
    sig_f = cumulative_simpson(row_norms(foot_spl(fine, 1)), fine[1] - fine[0])
    sig = np.interp(uu, fine, sig_f)
    sig -= np.interp(0.0, fine, sig_f)
    L = float(np.interp(U, uu, sig))
    slope, ramp = lift_profile(extension_length, lift_angle, lift_length, lift_height)
    past = np.maximum(-sig, sig - L)  # how far the foot is beyond the course's end
    h = lift_height_at(np.maximum(past - extension_length, 0.0), slope, max(ramp * lift_length, 1e-6))
    extra = np.zeros_like(h)
    if cover is not None and getattr(cover, "cover", None) is not None:
        u_dep = np.linspace(0.0, U, 200)
        d1f, d2f = foot_spl(u_dep, 1), foot_spl(u_dep, 2)
        nd = BSpline.construct_fast(fn_spl.t, fn_spl.c[:, 3:], fn_spl.k)(u_dep)
        kn = np.abs(np.sum(d2f * _unit(nd), axis=1)) / np.maximum(np.sum(d1f * d1f, axis=1), 1e-18)
        kappa = max(UNKNOWN_CURVATURE_MIN, UNKNOWN_CURVATURE_FACTOR * float(kn.max()))
        extra = unknown_allowance(past, sig, L, cover.covered(foot[:, :2]), kappa)
        h = h + extra
    tcp = foot + h[:, None] * n_unit
    # TCP arc length (= foot arc length on the deposit and the extensions, where h = 0)
    p_spl = interpolating_spline(uu, tcp, 5)
    s_f = cumulative_simpson(row_norms(p_spl(fine, 1)), fine[1] - fine[0])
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
            np.linspace(s_start, 0.0, n_app + 1)[:-1],
            np.linspace(0.0, L, n_dep + 1),
            np.linspace(L, s_end, n_ret + 1)[1:],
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
    # u(s) by a cubic through the dense table: linear interpolation would leave ~10 nm errors
    # whose slope shows as a 1e-5 ripple of the laydown speed
    u_s = interpolating_spline(s_f, fine, 3)(s_all)
    u_s[np.argmin(np.abs(s_all))] = 0.0
    u_s[np.argmin(np.abs(s_all - L))] = U
    p_s = p_spl(u_s)
    head = _unit(foot_spl(u_s, 1))  # travel direction of the foot: the tool keeps its attitude on the lift
    n_s = BSpline.construct_fast(fn_spl.t, fn_spl.c[:, 3:], fn_spl.k)(u_s)
    if surface is None and normals is not None:
        # the file's normals are the mold's: the roller axis follows them and the heading is made
        # ⊥ to them. The fit smooths the curve's heights within its tolerance (at a 80 mm crest
        # 0.15–0.45 mm, a tangent 1.9° off the mold's), so the normal made ⊥ the curve's tangent
        # tilted the roller by as much; the tool now pitches that little against the path instead
        n_s = _unit(n_s)
        head = _unit(head - np.sum(head * n_s, axis=1, keepdims=True) * n_s)
    else:  # on a surface the heading is its tangent: the normal made ⊥ it (rounding only)
        n_s = _unit(n_s - np.sum(n_s * head, axis=1, keepdims=True) * head)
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
    c = path.curve(s)
    p = c[:, :3]
    h = _unit(c[:, 3:6])
    n = c[:, 6:9]
    n = _unit(n - np.sum(n * h, axis=1, keepdims=True) * h)
    T = np.zeros((len(s), 4, 4))
    T[:, :3, 0] = -h
    T[:, :3, 2] = -n
    T[:, :3, 1] = cross(-n, -h)
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


def curvature(path: ToolPath, s: np.ndarray) -> np.ndarray:
    """Curvature |p''(s)| (1/m) of the tool path (arc-length parameterised)."""
    return np.linalg.norm(path.position(s, 2), axis=1)
