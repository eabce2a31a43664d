"""The mold surface in the laminate frame: closest point, normal and curvatures.

Every course of a laminate lies on one mold (plies stack on it). The planner presses the roller
along the mold normal and lays the course *on* the surface, so it needs the surface itself, not
only the waypoints. Where it comes from (:attr:`Mold.source`):

* ``mesh``: a triangle mesh of the mold (STL, OBJ, PLY; ``--mold FILE`` or ``[mold] mesh`` in the
  cell file), in the laminate frame. The upward-facing part of the mesh is sampled densely and
  a smooth height field is fitted to the samples (within the chord error of the triangulation).
* ``reconstructed``: no mesh: a smooth height field fitted to *all* waypoints of the file
  (every layer lies on the same mold). The height terraces of design exports (waypoint heights
  of the design mesh's facets, 1–4 mm steps where its lines are crossed) are averaged out.
  Files whose layers do not lie on one surface (the joint fit explains a layer much worse than
  the layer's own fit does: ExampleRik2/3/4) get one surface per layer.
* ``flat``: every waypoint at one height: the plane.
* ``file``: six-column courses keep their own normals (decided per course by the planner).

The surface is a height field z = f(x, y) over the laminate xy plane: a quintic tensor-product
B-spline (C⁴, so normals are C³ and a course on it is smooth to the joint jerk), fitted by
penalised least squares (a P-spline: small second-difference penalty, which also continues the
surface linearly beyond the covered area, where the approach and lift of the outer courses
go). Molds whose surface is not a graph over the laminate xy plane (slopes near 90°) are not
supported.

Sign conventions: the normal n points away from the mold (up, +z side). The normal curvature
κₙ along a tangent direction is positive where the surface bends *towards* n (concave, as seen
by the roller): a roller of radius r touches a concave surface only where κₙ ≤ 1/r.
Units: metres, 1/m.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # SciPy is imported where a surface is fitted (a process that only uses one needs none)
    from scipy.interpolate import NdBSpline

DEGREE = 5
#: Knot spacing of the height field fitted to a mesh (m).
KNOTS_MESH = 0.015
#: Margin of the fitted domain around the data (m): the approach and lift go beyond the courses.
DOMAIN_MARGIN = 0.15
#: Dimensionless weights of the second- and first-difference penalties.
PENALTY_2 = 0.1
PENALTY_1 = 1e-7
#: Steps of the closest-point projection (at most), and the xy step (m) below which it has
#: converged: a Gauss-Newton step (linear convergence), a Newton step (quadratic: the error left
#: is ~C·step², C ≈ 0.6 /m on the curved samples — a step of 1e-5 m leaves ≤ 6e-11 m).
PROJECTION_STEPS = 8
PROJECTION_TOL = 1e-9
PROJECTION_NEWTON_TOL = 1e-5
#: A projection step whose largest xy part exceeds this (m) is checked against the disk the
#: closest point lies in (smaller ones cannot throw a point far).
PROJECTION_RIM_CHECK = 1e-3
#: Planes: waypoint heights within this count as one height (m).
FLAT_TOL = 1e-6
#: Normals of mesh faces taken as the mold's top side have nz above this.
MESH_UP_MIN = 0.05
#: Mesh sample spacing (m).
MESH_SAMPLE_SPACING = 0.003

#: Height fields tried for a reconstruction, smoothest first: (knot spacing m, penalty). Finer
#: ones follow the inconsistencies of the waypoints (the roller's normal then wobbles: on
#: ExampleRik2 15 mm knots halve the laydown speed against 25 mm).
RECONSTRUCT_STEPS = ((0.04, 0.1), (0.025, 0.03))
#: A reconstruction explains the waypoints when its height residual rms is below this (m).
RECONSTRUCT_RMS = 1.0e-3
#: The area a fitted surface knows: within this (xy, m) of a point it was fitted to. Beyond it
#: the surface is its fit's continuation (linear), not the mold.
COVER_RADIUS = 0.03
COVER_STEP = 0.005  # m, cells of the map of that area
#: Layers count as lying on one surface when the joint fit's residual rms is within 1.5 × a
#: layer's own fit rms + this (m).
ONE_SURFACE_SLACK = 0.5e-3

SOURCES = ("mesh", "reconstructed", "flat", "file")


class SurfaceError(ValueError):
    """A mold surface that cannot be built (message names the file and why)."""


#: Points :meth:`HeightField.evaluate` takes at a time: their temporaries (36 values a point
#: and derivative order) then stay in the core's cache. In one piece the roller's ~8500 points
#: took 3.7–4.8 ms (2.2× the stacked matrix products before), 3000 points at second order 2.7 ms
#: at 4096 a piece; at 2048 0.8 and 0.45 ms (1.7 and 0.75 ms before).
EVALUATE_CHUNK = 2048


@dataclass(frozen=True, eq=False)
class HeightField:
    """A smooth surface z = f(x, y) in the laminate frame (quintic tensor-product B-spline).

    Attributes:
        tx, ty: knot vectors (m). coef: (nx, ny) coefficients (m).
        rms: RMS height residual of the fit at the data it was fitted to (m).
        max_residual: largest |height residual| (m).
    """

    tx: np.ndarray
    ty: np.ndarray
    coef: np.ndarray
    rms: float = 0.0
    max_residual: float = 0.0
    cover: np.ndarray | None = None
    """(nx, ny) bool map of the area the fitted data cover (cells of ``cover_step`` from
    ``cover_lo``; within :data:`COVER_RADIUS` of a point), None: known everywhere (a plane)."""
    cover_lo: tuple[float, float] = (0.0, 0.0)
    cover_step: float = COVER_STEP
    _cells: np.ndarray = field(init=False, repr=False)
    """(cells x · cells y, 6, 6) power-form coefficients of each knot cell, cell (i, j) at
    i · (cells y) + j (see __post_init__)."""
    _xk: np.ndarray = field(init=False, repr=False)
    """Cell edges in x (the distinct knots), m."""
    _yk: np.ndarray = field(init=False, repr=False)
    _hx: np.ndarray = field(init=False, repr=False)
    """Cell widths in x, y, m."""
    _hy: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # the surface as one bivariate quintic per knot cell, in the cell's unit coordinates
        # (ξ, η) ∈ [0, 1]²: f = Σ C[i, j, p, q] ξᵖ ηᵠ (evaluated with a handful of array
        # operations, where a de Boor evaluation per derivative costs far more per call)
        k = DEGREE
        coef = np.asarray(self.coef, float)
        mx, my = _span_polynomials(self.tx), _span_polynomials(self.ty)
        nsx, nsy = len(mx), len(my)
        r = np.arange(k + 1)
        patch = coef[(np.arange(nsx)[:, None] + r)[:, None, :, None], (np.arange(nsy)[:, None] + r)[None, :, None, :]]
        cells = np.einsum("iap,ijab,jbq->ijpq", mx, patch, my)  # (nsx, nsy, 6, 6)
        object.__setattr__(self, "_cells", np.ascontiguousarray(cells).reshape(nsx * nsy, k + 1, k + 1))
        object.__setattr__(self, "_xk", np.ascontiguousarray(self.tx[k : len(self.tx) - k]))  # span edges
        object.__setattr__(self, "_yk", np.ascontiguousarray(self.ty[k : len(self.ty) - k]))
        object.__setattr__(self, "_hx", np.diff(self._xk))  # span widths
        object.__setattr__(self, "_hy", np.diff(self._yk))

    def __getstate__(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.init}  # the cells are rebuilt

    def __setstate__(self, state: dict) -> None:
        for name, value in state.items():
            object.__setattr__(self, name, value)
        self.__post_init__()

    @property
    def spline(self) -> NdBSpline:
        """The same surface as a SciPy :class:`~scipy.interpolate.NdBSpline` (for reference)."""
        from scipy.interpolate import NdBSpline

        return NdBSpline((self.tx, self.ty), self.coef, DEGREE)

    @classmethod
    def plane(cls, z0: float, lo: np.ndarray, hi: np.ndarray) -> "HeightField":
        """The plane z = z0 over the box lo..hi (xy, m)."""
        tx = _knots(lo[0], hi[0], 1)
        ty = _knots(lo[1], hi[1], 1)
        return cls(tx, ty, np.full((len(tx) - DEGREE - 1, len(ty) - DEGREE - 1), float(z0)))

    def evaluate(self, xy: np.ndarray, order: int = 0) -> tuple[np.ndarray, ...]:
        """f and its partial derivatives at points xy (K, 2), in one pass: order 0 → (f,);
        1 → (f, fx, fy); 2 → (f, fx, fy, fxx, fxy, fyy). Beyond the knots the boundary cells'
        polynomials are continued (as SciPy's B-splines with ``extrapolate=True``)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        return self._evaluate(xy[:, 0], xy[:, 1], order)

    def _evaluate(self, x: np.ndarray, y: np.ndarray, order: int) -> tuple[np.ndarray, ...]:
        """:meth:`evaluate` at points (x (K,), y (K,)).

        Every point's cell polynomial is gathered as (6, 6, K) and contracted with the powers
        of its unit coordinates, (order + 1, 6, K) each, over whole rows of points: ∂ᵃ_ξ ∂ᵇ_η f
        = Σ_p ξᵖ⁽ᵃ⁾ Σ_q C[p, q] ηᵠ⁽ᵇ⁾. A stacked matrix product per point
        (``px @ (C @ pyᵀ)``) made one BLAS call per point and took ~12 % of a course's
        instructions (the roller's ~8500 points); the sums' order differs from BLAS's (values
        within rounding of it, ~1e-16 relative). Many points are taken :data:`EVALUATE_CHUNK` at a
        time (each point's values are its own, the same in any piece)."""
        if len(x) > EVALUATE_CHUNK:
            parts = [
                self._evaluate(x[a : a + EVALUATE_CHUNK], y[a : a + EVALUATE_CHUNK], order)
                for a in range(0, len(x), EVALUATE_CHUNK)
            ]
            return tuple(np.concatenate(v) for v in zip(*parts))
        xk, yk = self._xk, self._yk
        i = np.searchsorted(xk, x, side="right") - 1
        j = np.searchsorted(yk, y, side="right") - 1
        np.minimum(np.maximum(i, 0, out=i), len(xk) - 2, out=i)  # beyond the knots: the boundary cells
        np.minimum(np.maximum(j, 0, out=j), len(yk) - 2, out=j)
        hx, hy = self._hx[i], self._hy[j]
        k = len(x)
        pw = _powers(np.concatenate(((x - xk[i]) / hx, (y - yk[j]) / hy)), order)
        px, py = pw[..., :k], pw[..., k:]  # (order+1, 6, K) each: ξᵖ, ηᵠ and their derivatives
        # C[p, q] at each point as rows over the points, (6, 6, K): the cells gathered whole and
        # turned (a gather along the last axis costs ~2.5× as much)
        c = np.ascontiguousarray(np.take(self._cells, i * (len(yk) - 1) + j, axis=0).transpose(1, 2, 0))
        # rows[b, p] = Σ_q C[p, q] ∂ᵇηᵠ, then ∂ᵃ_ξ ∂ᵇ_η f = M[a, b] = Σ_p ∂ᵃξᵖ rows[b, p]
        rows = np.add.reduce(c * py[:, None], axis=2)  # (order+1, 6, K)
        if order == 0:
            return (np.add.reduce(px[0] * rows[0], axis=0),)
        m = np.add.reduce(px[:, None] * rows[None], axis=2)  # (order+1, order+1, K); a + b ≤ order used
        f, fx, fy = m[0, 0], m[1, 0] / hx, m[0, 1] / hy
        if order == 1:
            return f, fx, fy
        return f, fx, fy, m[2, 0] / (hx * hx), m[1, 1] / (hx * hy), m[0, 2] / (hy * hy)

    def height(self, xy: np.ndarray, nu: tuple[int, int] = (0, 0)) -> np.ndarray:
        """f or a partial derivative ∂^(a+b) f/∂x^a ∂y^b (a + b ≤ 2) at points xy (..., 2)."""
        xy = np.asarray(xy, float)
        a, b = nu
        if a + b > 2:
            raise ValueError(f"derivative order {nu} not supported (at most 2 in all)")
        vals = self.evaluate(xy.reshape(-1, 2), a + b)
        pick = {(0, 0): 0, (1, 0): 1, (0, 1): 2, (2, 0): 3, (1, 1): 4, (0, 2): 5}[(a, b)]
        return vals[pick].reshape(xy.shape[:-1])

    def _derivs(self, xy: np.ndarray, second: bool = False):
        vals = self.evaluate(xy, 2 if second else 1)
        return vals[1:]

    def covered(self, xy: np.ndarray) -> np.ndarray:
        """(K,) bool: whether the points xy (K, 2) (m) lie in the area of the data the surface was
        fitted to (waypoints or mesh samples, within :data:`COVER_RADIUS`); everywhere for a
        surface without a cover map."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        if self.cover is None:
            return np.ones(len(xy), bool)
        ij = np.floor((xy - np.asarray(self.cover_lo)) / self.cover_step).astype(np.int64)
        n = np.asarray(self.cover.shape)
        inside = np.all((ij >= 0) & (ij < n), axis=1)
        out = np.zeros(len(xy), bool)
        out[inside] = self.cover[ij[inside, 0], ij[inside, 1]]
        return out

    def normal_xy(self, xy: np.ndarray) -> np.ndarray:
        """Unit normal (..., 3) (+z side) of the surface point above xy (..., 2)."""
        xy = np.asarray(xy, float)
        _, fx, fy = self.evaluate(xy.reshape(-1, 2), 1)
        return _normal(fx, fy).reshape(xy.shape[:-1] + (3,))

    def project(self, p: np.ndarray, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Closest points (K, 3) on the surface offset by ``offset`` (m) along its normal, and the
        unit normals (K, 3) there, for points p (K, 3).

        Newton's method on the foot's xy for ½|p − (x, y, f)|² (the closest point of the offset
        surface lies on the same normal: its foot is the base surface's closest point), from the
        points' own xy: the Hessian JᵀJ − r_z ∇²f, J = [[1, 0], [0, 1], [fx, fy]], converges
        quadratically (2–3 steps for a point within a few cm of the mold, where Gauss-Newton's
        JᵀJ alone took 5–7: :data:`PROJECTION_NEWTON_TOL`); where the Hessian is not positive definite (a point beyond the
        centre of curvature of a concave bend) the step is Gauss-Newton's, and no step leaves the
        disk the closest point lies in (within the distance of the surface point at hand)."""
        p = np.asarray(p, float).reshape(-1, 3)
        px, py, pz = (np.ascontiguousarray(p[:, d]) for d in range(3))
        x, y = px.copy(), py.copy()
        for _ in range(PROJECTION_STEPS):
            z, fx, fy, fxx, fxy, fyy = self._evaluate(x, y, 2)
            rx, ry, rz = px - x, py - y, pz - z
            b1 = rx + fx * rz
            b2 = ry + fy * rz
            a11 = 1.0 + fx * fx - rz * fxx
            a12 = fx * fy - rz * fxy
            a22 = 1.0 + fy * fy - rz * fyy
            det = a11 * a22 - a12 * a12
            tol = PROJECTION_NEWTON_TOL
            convex = (a11 > 0.0) & (det > 0.0)
            if not convex.all():  # Gauss-Newton where not convex
                gn = ~convex
                a11[gn], a12[gn], a22[gn] = 1.0 + fx[gn] ** 2, fx[gn] * fy[gn], 1.0 + fy[gn] ** 2
                det[gn] = a11[gn] * a22[gn] - a12[gn] ** 2
                tol = PROJECTION_TOL
            dx = (a22 * b1 - a12 * b2) / det
            dy = (a11 * b2 - a12 * b1) / det
            step = float(np.abs(dx).max() + np.abs(dy).max())
            if step > PROJECTION_RIM_CHECK:
                # the closest point is no farther from p than the surface point at hand: a step
                # that would leave that disk (xy within |r| of p's) ends on its rim
                ox, oy = x + dx - px, y + dy - py
                far = ox * ox + oy * oy - (rx * rx + ry * ry + rz * rz)
                if (far > 0.0).any():
                    rim = np.sqrt((ox * ox + oy * oy - far) / (ox * ox + oy * oy))
                    rim[far <= 0.0] = 1.0
                    dx, dy = px + ox * rim - x, py + oy * rim - y
                    tol = PROJECTION_TOL
                    step = float(np.abs(dx).max() + np.abs(dy).max())
            x += dx
            y += dy
            if step < tol:
                # converged: the height and slopes at the last step's end from the derivatives
                # at its start (second-order Taylor: the slopes' error ~½|f‴|·step², ≲ 3e-9
                # for a step of 1e-5 m on a mold bending at 5 /m over 0.1 m; one evaluation less)
                hx, hy = 0.5 * dx, 0.5 * dy
                z = z + dx * (fx + fxx * hx + fxy * hy) + dy * (fy + fxy * hx + fyy * hy)
                fx, fy = fx + fxx * dx + fxy * dy, fy + fxy * dx + fyy * dy
                break
        else:
            z, fx, fy = self._evaluate(x, y, 1)
        n = _normal(fx, fy)
        foot = np.column_stack((x, y, z))
        if offset:
            foot += offset * n
        return foot, n

    def lift(self, p: np.ndarray, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points (K, 3) of the (offset) surface above or below points p (K, 3) — their x, y kept,
        the height taken from the surface — and the unit normals (K, 3) there. The design
        tool's in-plane coordinates are clean and its heights are not (terraces): this keeps
        what is right, where the closest point would turn a height error into a lateral one."""
        p = np.asarray(p, float).reshape(-1, 3)
        z, fx, fy = self.evaluate(p[:, :2], 1)
        n = _normal(fx, fy)
        return np.column_stack((p[:, :2], z)) + offset * n, n

    def signed_distance(self, p: np.ndarray, offset: float = 0.0) -> np.ndarray:
        """Signed distance (K,) of points p (K, 3) from the (offset) surface, > 0 on the normal side."""
        foot, n = self.project(p, offset)
        return np.sum((np.asarray(p, float).reshape(-1, 3) - foot) * n, axis=1)

    def normal_curvature(self, p: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Normal curvature κₙ (K,) (1/m) at surface points p (K, 3) along tangent directions d
        (K, 3); > 0 where the surface bends towards its normal (concave for the roller)."""
        xy = np.asarray(p, float).reshape(-1, 3)[:, :2]
        fx, fy, fxx, fxy, fyy = self._derivs(xy, second=True)
        d = np.asarray(d, float).reshape(-1, 3)
        a1, a2 = d[:, 0], d[:, 1]  # parameter direction: the tangent's xy part
        w = np.sqrt(1.0 + fx * fx + fy * fy)
        ii = (fxx * a1 * a1 + 2.0 * fxy * a1 * a2 + fyy * a2 * a2) / w
        g = a1 * a1 + a2 * a2 + (fx * a1 + fy * a2) ** 2
        return ii / np.maximum(g, 1e-300)

    def principal_curvatures(self, p: np.ndarray) -> np.ndarray:
        """Principal curvatures (K, 2) at surface points p (K, 3), 1/m (same sign convention)."""
        xy = np.asarray(p, float).reshape(-1, 3)[:, :2]
        fx, fy, fxx, fxy, fyy = self._derivs(xy, second=True)
        w = np.sqrt(1.0 + fx * fx + fy * fy)
        E, F, G = 1 + fx * fx, fx * fy, 1 + fy * fy
        L, M, N = fxx / w, fxy / w, fyy / w
        K = (L * N - M * M) / (E * G - F * F)
        H = (E * N - 2 * F * M + G * L) / (2 * (E * G - F * F))
        disc = np.sqrt(np.maximum(H * H - K, 0.0))
        return np.stack((H - disc, H + disc), axis=1)


def _normal(fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """Unit normals (K, 3) (+z side) of a height field from its slopes fx, fy (K,)."""
    w = np.sqrt(fx * fx + fy * fy + 1.0)  # np.linalg.norm's arithmetic: the squares summed in order
    out = np.empty(np.shape(fx) + (3,))
    np.divide(-fx, w, out=out[..., 0])
    np.divide(-fy, w, out=out[..., 1])
    np.divide(1.0, w, out=out[..., 2])
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products (..., 3) of 3-vectors a, b (..., 3) (broadcast): the arithmetic of
    ``np.cross`` without its per-call overhead (several per tool path and fit)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def geodesic_curvature(d1: np.ndarray, d2: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """Signed geodesic (steering) curvature (n,) (1/m) of a curve from its derivatives c′, c″
    (n, 3) (any regular parameter) on a surface with unit normals (n, 3) (None: laminate +z):
    κ_g = (c′ × c″) · n / |c′|³, the curvature in the surface's tangent plane, how sharply
    the tow is *steered* (the normal part, the tow following the mold, does not count)."""
    if normals is None:
        normals = np.array([0.0, 0.0, 1.0])
    sp = np.maximum(np.linalg.norm(d1, axis=-1), 1e-12)
    t = d1 / sp[..., None]
    # n made ⊥ t (given normals need not be exactly ⊥ the tangent)
    n = normals - np.sum(normals * t, axis=-1, keepdims=True) * t
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return np.sum(cross(d1, d2) * n, axis=-1) / sp**3


def _basis_derivatives(t: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """The DEGREE + 1 B-splines non-zero on each span i of ``spans`` (S,) (row r: B_{i−DEGREE+r})
    and all their derivatives at x = 0, for per-span knot vectors t (S, len): (S, DEGREE + 1
    derivative orders, DEGREE + 1) (Cox–de Boor and the derivative recursion, every span at
    once; used once per surface to tabulate the polynomial pieces)."""
    k = DEGREE
    n = len(spans)
    rows = np.arange(n)[:, None]
    bases = [np.ones((n, 1))]  # the non-zero basis of each degree 0..k on each span
    for j in range(1, k + 1):
        prev, new, saved = bases[-1], np.empty((n, j + 1)), np.zeros(n)
        for r in range(j):
            right, left = t[rows[:, 0], spans + r + 1] - 0.0, 0.0 - t[rows[:, 0], spans + 1 - j + r]
            temp = prev[:, r] / (right + left)
            new[:, r] = saved + right * temp
            saved = left * temp
        new[:, j] = saved
        bases.append(new)
    out = np.empty((n, k + 1, k + 1))
    for d in range(k + 1):
        D = bases[k - d]
        for p in range(
            k - d + 1, k + 1
        ):  # B′_{m,p} = p (B_{m,p−1}/(t_{m+p} − t_m) − B_{m+1,p−1}/(t_{m+p+1} − t_{m+1}))
            Dp = np.zeros((n, p + 2))
            Dp[:, 1:-1] = D
            m = spans[:, None] - p + np.arange(p + 1)
            den1, den2 = t[rows, m + p] - t[rows, m], t[rows, m + p + 1] - t[rows, m + 1]
            D = p * (
                np.divide(Dp[:, :-1], den1, out=np.zeros((n, p + 1)), where=den1 > 0.0)
                - np.divide(Dp[:, 1:], den2, out=np.zeros((n, p + 1)), where=den2 > 0.0)
            )
        out[:, d] = D
    return out


def _span_polynomials(t: np.ndarray) -> np.ndarray:
    """Power-form coefficients (n_spans, DEGREE + 1 basis, DEGREE + 1 powers) of the B-splines
    of knots t on each non-empty span, in the span's unit coordinate ξ = (x − t_i)/(t_{i+1} − t_i):
    the Taylor coefficients at the span start, d^p B/dξ^p (0)/p!, from the knots in that
    coordinate (so no power of the span length is formed)."""
    k = DEGREE
    spans = np.arange(k, len(t) - k - 1)
    fact = np.cumprod(np.concatenate(([1.0], np.arange(1.0, k + 1))))
    unit = (t[None, :] - t[spans, None]) / (t[spans + 1] - t[spans])[:, None]  # each span's knots
    return (_basis_derivatives(unit, spans) / fact[:, None]).transpose(0, 2, 1)


_POWERS = np.arange(DEGREE + 1, dtype=float)
#: The factors of the powers' first and second derivatives: p and p (p − 1).
_POWER_FACTORS = (_POWERS[1:], _POWERS[2:] * _POWERS[1:-1])


def _powers(x: np.ndarray, order: int) -> np.ndarray:
    """(order + 1, DEGREE + 1, K): xᵖ (p = 0..DEGREE) at points x (K,) and their first
    ``order`` derivatives, each power a row over the points (formed by successive products,
    as ``np.vander`` does)."""
    out = np.empty((order + 1, DEGREE + 1, len(x)))
    pw = out[0]
    pw[0] = 1.0
    pw[1] = x
    for p in range(2, DEGREE + 1):
        np.multiply(pw[p - 1], x, out=pw[p])
    for d in range(1, order + 1):
        out[d, :d] = 0.0
        np.multiply(pw[: DEGREE + 1 - d], _POWER_FACTORS[d - 1][:, None], out=out[d, d:])
    return out


# --------------------------------------------------------------------------------------------
# fitting
# --------------------------------------------------------------------------------------------
def _knots(a: float, b: float, n_int: int) -> np.ndarray:
    return np.concatenate((np.full(DEGREE, a), np.linspace(a, b, n_int + 1), np.full(DEGREE, b)))


def _difference(n: int, order: int):
    from scipy import sparse

    D = sparse.eye(n, format="csr")
    for _ in range(order):
        D = D[1:] - D[:-1]
    return D


def _design_rows(xy: np.ndarray, tx: np.ndarray, ty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tensor-product B-spline collocation rows at points xy (N, 2): each point's 36
    non-zero values (N, 36) (the row-wise Kronecker product of its x and y rows, value a·6 + b
    for x basis ix + a and y basis iy + b) and its first coefficient index ix·ny + iy (N,)
    (coefficient (i, j) at i·ny + j, as in ``coef.ravel()``); the columns of value a·6 + b are
    that index plus :func:`_block_offsets`\\[a·6 + b]."""
    from scipy.interpolate import BSpline

    ny = len(ty) - DEGREE - 1
    Bx = BSpline.design_matrix(np.clip(xy[:, 0], tx[0], tx[-1]), tx, DEGREE).tocsr()
    By = BSpline.design_matrix(np.clip(xy[:, 1], ty[0], ty[-1]), ty, DEGREE).tocsr()
    k1 = DEGREE + 1
    vx, ix = Bx.data.reshape(-1, k1), Bx.indices.reshape(-1, k1)
    vy, iy = By.data.reshape(-1, k1), By.indices.reshape(-1, k1)
    vals = (vx[:, :, None] * vy[:, None, :]).reshape(len(xy), -1)
    return vals, ix[:, 0] * ny + iy[:, 0]


def _block_offsets(ny: int) -> np.ndarray:
    """(36,) column offsets of a point's 36 values from its first coefficient index."""
    a = np.arange(DEGREE + 1)
    return (a[:, None] * ny + a[None, :]).ravel()


def fit_height_field(
    points: np.ndarray, spacing: float = 0.04, margin: float = DOMAIN_MARGIN, penalty: float = PENALTY_2
) -> HeightField:
    """Penalised least-squares height field through scattered points (N, 3) (laminate frame).

    The domain is the points' xy box grown by ``margin``; knots every ``spacing`` (m). Where
    there are no points (outside the covered area, between courses) the penalty continues the
    surface smoothly (linearly).

    The normal equations are banded (a coefficient couples with those up to 5 knots away in x
    and y: half-bandwidth 5·ny + 5) and positive definite: they are assembled in LAPACK's
    banded storage — the points' part from one 36 × 36 Gram block per knot cell with points,
    the penalties from their sparse differences — and solved by banded Cholesky
    (``solveh_banded``). A sparse AᵀA and SuperLU took twice as long (a 1000-course file's
    37 000 waypoints: 139 → ~60 ms a fit); the coefficients agree to rounding.
    """
    from scipy import sparse
    from scipy.linalg import solveh_banded

    p = np.asarray(points, float).reshape(-1, 3)
    if len(p) < 3:
        raise SurfaceError("fewer than 3 points to fit a mold surface to")
    lo = p[:, :2].min(axis=0) - margin
    hi = p[:, :2].max(axis=0) + margin
    nix = int(max(np.ceil((hi[0] - lo[0]) / spacing), 2))
    niy = int(max(np.ceil((hi[1] - lo[1]) / spacing), 2))
    tx, ty = _knots(lo[0], hi[0], nix), _knots(lo[1], hi[1], niy)
    nx, ny = len(tx) - DEGREE - 1, len(ty) - DEGREE - 1
    n = nx * ny
    vals, first = _design_rows(p[:, :2], tx, ty)
    off = _block_offsets(ny)
    cols = first[:, None] + off  # (N, 36)
    z = p[:, 2]
    Aty = np.bincount(cols.ravel(), weights=(vals * z[:, None]).ravel(), minlength=n)
    # AᵀA: the points of one knot cell share their 36 columns; one Gram block per cell
    order = np.argsort(first, kind="stable")
    keys = first[order]
    starts = np.flatnonzero(np.concatenate(([True], keys[1:] != keys[:-1])))
    bounds = np.append(starts, len(keys))
    sorted_vals = vals[order]
    gram = np.stack([sorted_vals[a:b].T @ sorted_vals[a:b] for a, b in zip(bounds[:-1], bounds[1:])])
    kd = DEGREE * ny + DEGREE  # half-bandwidth
    upper = off[:, None] <= off[None, :]  # (36, 36): the pairs (row ≤ column) of the upper band
    ra, cb = np.nonzero(upper)
    band_row = kd + off[ra] - off[cb]  # LAPACK upper storage: ab[kd + i − j, j] = M[i, j]
    band_col = keys[starts][:, None] + off[cb][None, :]  # (cells, pairs)
    ab = np.bincount(
        (band_row[None, :] * n + band_col).ravel(), weights=gram[:, ra, cb].ravel(), minlength=(kd + 1) * n
    ).reshape(kd + 1, n)
    scale = float(np.einsum("ij,ij->", vals, vals)) / n  # the mean of AᵀA's diagonal
    Ix, Iy = sparse.eye(nx), sparse.eye(ny)
    P2 = sum(
        D.T @ D
        for D in (
            sparse.kron(_difference(nx, 2), Iy),
            sparse.kron(Ix, _difference(ny, 2)),
            2 * sparse.kron(_difference(nx, 1), _difference(ny, 1)),
        )
    )
    P1 = sum(D.T @ D for D in (sparse.kron(_difference(nx, 1), Iy), sparse.kron(Ix, _difference(ny, 1))))
    pen = (penalty * scale * P2 + PENALTY_1 * scale * P1 + 1e-12 * scale * sparse.eye(n)).tocoo()
    keep = pen.row <= pen.col
    ab += np.bincount(
        ((kd + pen.row[keep] - pen.col[keep]) * n + pen.col[keep]).astype(np.int64),
        weights=pen.data[keep],
        minlength=(kd + 1) * n,
    ).reshape(kd + 1, n)
    c = solveh_banded(ab, Aty, lower=False, check_finite=False)
    res = np.einsum("ij,ij->i", vals, c[cols]) - z
    cover = _cover_map(p[:, :2], lo, hi)
    return HeightField(
        tx,
        ty,
        c.reshape(nx, ny),
        float(np.sqrt(np.mean(res * res))),
        float(np.abs(res).max()),
        cover=cover,
        cover_lo=(float(lo[0]), float(lo[1])),
    )


def _cover_map(xy: np.ndarray, lo: np.ndarray, hi: np.ndarray, step: float = COVER_STEP) -> np.ndarray:
    """(nx, ny) bool: the cells of ``step`` (m) from ``lo`` to ``hi`` within :data:`COVER_RADIUS`
    of a point xy (N, 2) (each point's cell, grown by a disk)."""
    from scipy.ndimage import binary_dilation

    n = np.ceil((np.asarray(hi) - np.asarray(lo)) / step).astype(np.int64) + 1
    ij = np.clip(np.floor((xy - lo) / step).astype(np.int64), 0, n - 1)
    grid = np.zeros(n, bool)
    grid[ij[:, 0], ij[:, 1]] = True
    r = int(np.ceil(COVER_RADIUS / step))
    a, b = np.mgrid[-r : r + 1, -r : r + 1]
    return binary_dilation(grid, structure=a * a + b * b <= r * r)


def reconstruct(points: np.ndarray) -> HeightField:
    """The mold under waypoints (N, 3): the smoother of two height fields (knots 40, 25 mm) that
    explains the waypoints to within the height terraces of a design export (residual rms
    ≤ ``RECONSTRUCT_RMS``), else the finer."""
    surf = None
    for spacing, penalty in RECONSTRUCT_STEPS:
        surf = fit_height_field(points, spacing, penalty=penalty)
        if surf.rms <= RECONSTRUCT_RMS:
            break
    return surf


def load_mesh(path: str | Path, what: str = "mold mesh") -> Any:
    """The triangle mesh of an STL, OBJ or PLY file (``trimesh.Trimesh``, the file's units).

    Raises:
        SurfaceError: unreadable, or no triangles (the message names the file and ``what``).
    """
    import trimesh

    path = Path(path)
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as e:  # trimesh raises many kinds for unreadable files
        raise SurfaceError(f"{path}: cannot read the {what}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SurfaceError(f"{path}: no triangles in the {what}")
    return mesh


def mesh_samples(
    path: str | Path, transform: np.ndarray | None = None, spacing: float = MESH_SAMPLE_SPACING
) -> np.ndarray:
    """Points (N, 3) on the upward-facing faces of a mesh file (STL, OBJ, PLY; m, laminate
    frame), about ``spacing`` apart, plus its vertices on those faces."""
    mesh = load_mesh(path)
    V = np.asarray(mesh.vertices, float)
    if transform is not None:
        V = V @ transform[:3, :3].T + transform[:3, 3]
    F = np.asarray(mesh.faces)
    tri = V[F]  # (m, 3, 3)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(nrm, axis=1)
    ok = area2 > 1e-15
    up = np.zeros(len(F), bool)
    up[ok] = nrm[ok, 2] / area2[ok] > MESH_UP_MIN
    if not up.any():
        raise SurfaceError(f"{path}: no upward-facing triangles (is the mesh in the laminate frame, z up, in metres?)")
    tri = tri[up]
    # barycentric grid per triangle, as many points as its size needs
    edge = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    out = [tri.reshape(-1, 3)]
    for m in np.unique(np.clip(np.ceil(edge / spacing).astype(int), 1, 64)):
        sel = tri[np.clip(np.ceil(edge / spacing).astype(int), 1, 64) == m]
        i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
        keep = i + j <= m
        a, b = i[keep] / m, j[keep] / m
        w = np.stack((1 - a - b, a, b), axis=1)  # (q, 3)
        out.append(np.einsum("qk,tkd->tqd", w, sel).reshape(-1, 3))
    pts = np.concatenate(out)
    span = np.ptp(pts, axis=0)
    if span.max() > 50.0:
        raise SurfaceError(f"{path}: the mesh spans {span.max():.0f} units: it must be in metres")
    return pts


def mesh_surface(mesh: str | Path, transform: np.ndarray | None = None) -> tuple[HeightField, str]:
    """The height field of a mold mesh file (laminate frame; ``transform``: the placement, 4×4)
    and where it came from, for people (file name, fit figures)."""
    samples = mesh_samples(mesh, transform)
    surf = fit_height_field(samples, KNOTS_MESH, margin=DOMAIN_MARGIN)
    return surf, (
        f"mesh {Path(mesh).name} ({len(samples)} samples, fit rms {surf.rms * 1e3:.3f} mm, "
        f"max {surf.max_residual * 1e3:.3f} mm)"
    )


def file_digest(path: str | Path) -> str:
    """Hex blake2b (16 bytes) of a file's content: names a mold mesh between processes."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError as e:
        raise SurfaceError(f"{path}: cannot read the mold mesh: {e.strerror or e}") from None
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# the mold of a laminate
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Mold:
    """The surface a laminate is laid on, and how far each layer's courses lie above it.

    Attributes:
        surface: the mold surface (laminate frame, placement included).
        source: ``"mesh"``, ``"reconstructed"`` or ``"flat"``.
        detail: where it came from, for people (file name, fit figures).
        offsets: layer number → distance (m) of that layer's courses above the surface along its
            normal (ply stacking, and the height of the layer's waypoints above the mesh).
        layer_surfaces: layer number → its own reconstructed surface, for files whose layers do
            not lie on one surface (the ExampleRik samples); empty otherwise.
    """

    surface: HeightField
    source: str
    detail: str
    offsets: dict[int, float] = field(default_factory=dict)
    layer_surfaces: dict[int, HeightField] = field(default_factory=dict)

    def offset(self, layer: int) -> float:
        return float(self.offsets.get(layer, 0.0))

    def surface_of(self, layer: int) -> HeightField:
        """The surface the courses of ``layer`` are laid on."""
        return self.layer_surfaces.get(layer, self.surface)


def mold_body(mold: Mold | None) -> HeightField | None:
    """The surface to use as the mold's collision body (:func:`layla_planner.collision.cell_collision_model`):
    a mesh's or a reconstruction's; None for a flat mold (its box is the mold) and for files whose
    layers lie on surfaces of their own (no one surface is the mold)."""
    if mold is None or mold.source not in ("mesh", "reconstructed") or mold.layer_surfaces:
        return None
    return mold.surface


def laminate_mold(
    index,
    cell,
    stacking: str = "none",
    offset=(0.0, 0.0, 0.0),
    yaw_deg: float = 0.0,
    mesh: str | Path | None = None,
    repair: bool = False,
) -> Mold:
    """The mold of a laminate file (:class:`~layla_planner.laminate.LaminateIndex`).

    Args:
        stacking: resolved stacking mode, ``"ply"`` (layer of rank k lies (k − 1) plies above the
            surface) or ``"none"``.
        offset, yaw_deg: placement (see :mod:`layla_planner.placement`); the mesh moves with it.
        mesh: mold mesh file in the laminate frame, or None to reconstruct from the waypoints.
        repair: the courses are planned repaired (``--repair``): their repaired waypoints shape
            the reconstructed mold too (a course stored with its columns sorted on its own lies
            elsewhere than it is laid); a course without a certain repair keeps its own.
    """
    from .defects import MAX_COORDINATE, screen_course
    from .pathsearch import PlanningError
    from .placement import placement_matrix, prepare_course

    layers = index.layers()
    ranks = {layer: k + 1 for k, layer in enumerate(layers)}
    by_layer: dict[int, list[np.ndarray]] = {la: [] for la in layers}
    where: list[tuple[int, int, object, np.ndarray, np.ndarray]] = []  # layer, course, file, lines, points
    for e in index.entries:
        raw = index.read(e)
        if repair:
            try:
                raw, _ = screen_course(raw, cell.process.min_course_length, repair=True)
            except PlanningError:
                pass  # refused when planned: its waypoints as given
        if not float(np.abs(raw.points).max()) <= MAX_COORDINATE:
            continue  # not in metres (millimetres?): refused when planned, no part of the mold
        c = prepare_course(raw, 1, cell, "none", offset, yaw_deg)
        by_layer[e.layer].append(c.points)
        where.append((e.layer, e.course, index.path, raw.lines, c.points))
    pts = {la: np.concatenate(v) for la, v in by_layer.items() if v}
    if not pts:  # no course in metres: nothing to shape a mold (every course is refused)
        z = np.zeros(2)
        return Mold(HeightField.plane(0.0, z - 1.0, z + 1.0), "flat", "no course in metres: plane z = 0")
    every = np.concatenate(list(pts.values()))
    t = cell.process.ply_thickness
    if mesh is not None:
        surf, detail = mesh_surface(mesh, placement_matrix(offset, yaw_deg))
        source = "mesh"
        _check_mesh_under_courses(surf, Path(mesh).name, pts, where)
    elif float(np.ptp(every[:, 2])) <= FLAT_TOL:
        lo = every[:, :2].min(axis=0) - DOMAIN_MARGIN
        hi = every[:, :2].max(axis=0) + DOMAIN_MARGIN
        surf = HeightField.plane(float(every[0, 2]), lo, hi)
        source, detail = "flat", f"plane z = {every[0, 2] * 1e3:g} mm"
    else:
        # one surface for every layer: the layers' own heights above it are the offsets below
        surf = reconstruct(every)
        source = "reconstructed"
        detail = (
            f"reconstructed from {len(every)} waypoints (height residual rms "
            f"{surf.rms * 1e3:.2f} mm, max {surf.max_residual * 1e3:.2f} mm)"
        )
        # the layers are on one mold when the joint surface explains each of them about as well
        # as its own surface does (else: each layer keeps its own, as the file says); a layer the
        # joint surface explains within the terraces needs no fit of its own to tell
        joint = {la: float(np.sqrt(np.mean((surf.height(p[:, :2]) - p[:, 2]) ** 2))) for la, p in pts.items()}
        doubt = [la for la in pts if joint[la] > 1.5 * RECONSTRUCT_RMS + ONE_SURFACE_SLACK] if len(pts) > 1 else []
        own = {la: reconstruct(p) for la, p in pts.items()} if doubt else {}
        if own:
            apart = [la for la in doubt if joint[la] > 1.5 * own[la].rms + ONE_SURFACE_SLACK]
            if apart:
                offsets = {la: ((ranks[la] - 1) * t if stacking == "ply" else 0.0) for la in pts}
                detail = (
                    "reconstructed per layer: the layers do not lie on one surface ("
                    + ", ".join(
                        f"layer {la}: {p.shape[0]} waypoints, height residual rms "
                        f"{own[la].rms * 1e3:.2f} mm, max {own[la].max_residual * 1e3:.2f} mm"
                        for la, p in pts.items()
                    )
                    + ")"
                )
                return Mold(surf, source, detail, offsets, own)
    offsets = {}
    for la, p in pts.items():
        above = float(np.median(surf.signed_distance(p))) if source != "flat" else 0.0
        if abs(above) < 0.2 * t:
            above = 0.0
        offsets[la] = above + ((ranks[la] - 1) * t if stacking == "ply" else 0.0)
    return Mold(surf, source, detail, offsets)


#: The lowest layer of a file lies on its mold mesh within this (m, median of its waypoints'
#: distances along the normal): a ply stack's first plies, a mesh of the tool surface rather
#: than the part's — not a mesh in another frame or of another mold.
MESH_LOWEST_LAYER_TOL = 0.02


def _check_mesh_under_courses(surf: HeightField, name: str, pts: dict, where: list) -> None:
    """Refuse a mold mesh that is not under the file's courses: a waypoint outside the area the
    mesh covers (seen from above), or the lowest layer's waypoints farther from the mesh than
    :data:`MESH_LOWEST_LAYER_TOL` — a mesh in another frame (the robot's base, millimetres moved
    to the origin) or of another part. The courses would be laid on the fit's continuation, or
    lifted onto a surface the mold is not, and the collision check would measure the head
    against that surface. Raises :class:`SurfaceError` naming the mesh, the course and line."""
    for layer, course, path, lines, p in where:
        out = ~surf.covered(p[:, :2])
        if out.any():
            k = int(np.flatnonzero(out)[0])
            i, j = np.nonzero(surf.cover)
            x0, y0 = surf.cover_lo
            step = surf.cover_step
            raise SurfaceError(
                f"mold mesh {name}: L{layer} C{course} ({path}:{int(lines[k])}) runs outside the area the mesh covers "
                f"({out.mean():.0%} of its waypoints; the first at x {p[k, 0]:.3f} y {p[k, 1]:.3f} m in the laminate "
                f"frame, the mesh covers x {x0 + step * i.min():.3f}…{x0 + step * (i.max() + 1):.3f}, "
                f"y {y0 + step * j.min():.3f}…{y0 + step * (j.max() + 1):.3f} m): is the mesh in the laminate frame, "
                "and the mold of this part?"
            )
    above = {la: float(np.median(surf.signed_distance(p))) for la, p in pts.items()}
    low = min(above, key=lambda la: (round(above[la], 9), la))  # a flat file's layers alike: the first
    if abs(above[low]) > MESH_LOWEST_LAYER_TOL:
        raise SurfaceError(
            f"mold mesh {name}: the waypoints of layer {low}, the lowest, lie {abs(above[low]) * 1e3:.0f} mm "
            f"{'above' if above[low] > 0 else 'below'} the mesh's surface (median; a laminate lies on its mold within "
            f"{MESH_LOWEST_LAYER_TOL * 1e3:.0f} mm): is the mesh in the laminate frame, and the mold of this part?"
        )


def course_mold(points: np.ndarray) -> Mold:
    """The mold seen by a lone course (no file around it): the plane of its height when it is
    flat, else a height field fitted to its waypoints only (level across the course)."""
    p = np.asarray(points, float)
    if float(np.ptp(p[:, 2])) <= FLAT_TOL:
        return Mold(
            HeightField.plane(float(p[0, 2]), p[:, :2].min(0) - DOMAIN_MARGIN, p[:, :2].max(0) + DOMAIN_MARGIN),
            "flat",
            "plane of the course",
        )
    return Mold(reconstruct(p), "reconstructed", "reconstructed from this course only")
