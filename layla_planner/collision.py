"""Collision model of the cell: the whole arm, the AFP head, the table, the mold box and obstacles.

Model and data are kept apart as in pinocchio: a :class:`CollisionModel` is constant (built once
per cell and mold box by :func:`build_collision_model`) and holds a ``pinocchio.GeometryModel``
of coal primitives plus the same bodies as arrays; :func:`check_samples` is a pure function of it
and the joint values (K, 6), allocating its own scratch data per call.

Bodies (frames as in the URDF; lengths m):

* the arm: one capsule per link of the KR 210 R2700 extra (two for the link arm), their axes
  between the URDF's joint origins (KUKA's published 675/350/1150/−41/1200/215 mm, as in
  ROS-Industrial's kr210r2700extra macro), sized to envelope the outline; ``base_link`` is fixed;
* the AFP head: a capsule on ``tool0`` (``[collision] head``/``head_radius``), the housing only —
  it ends ``head_clearance`` above the TCP;
* the compaction roller: a capsule across the course through the roller's axis
  (``process.roller_radius``/``roller_width``), checked against the obstacles and the arm. It
  presses the tow onto the laminate by design, so against the mold, its surface and the table it
  is not a body of this model: there :mod:`layla_planner.roller` checks that it touches the mold
  only on its contact patch (a curved mold), and the lifts and the transfers' tool points keep it
  above the mold;
* the table (box below its plane; under a curved mold :data:`CURVED_TABLE_DROP` lower), the mold box (:class:`~layla_planner.placement.MoldBox`) and
  the cell file's ``[[obstacle]]`` boxes — fixed boxes (a mesh obstacle: its smallest oriented
  bounding box, which holds every vertex: conservative).

Pairs: every arm/head body against every fixed box, and arm bodies against each other except
adjacent links (they touch at their joint by construction) — filtered once, at build time. The
head is not checked against the mold box and the table where the roller is on the mold
(``contact`` samples: the deposit and its tangential extensions): there the head's pose is the
surface's (its fit to the roller and the lifts are checked against the surface itself by the
planner), it rides a fixed height above it. A curved mold's box (taller than
:data:`FLAT_MOLD`) is a bounding box the real surface lies below — it contains the head
wherever the surface is low — so the head is checked against it only for a flat mold, whose box
is the mold; the arm's links are checked against it always. Given the mold's surface (a mesh's or
a reconstruction's height field, :func:`surface_body`), a curved mold is that surface instead of
its box: the solid below it over the box's footprint, checked against every moving body, the
head included on the deposit (its housing ends above the roller; the roller's fit to the
surface is the planner's check); its distances are true to :data:`SURFACE_TOL` where the
surface bends less than 1/distance (see :class:`SurfaceBody`), lower bounds everywhere.

Speed: distances are screened in NumPy (:func:`_distances`): exact capsule–capsule and
capsule–box distances and the surface's lower and upper bounds (:class:`SurfaceBody`) at anchors
(every ``stride``-th sample and the last), every window between two anchors bounded from both by
how far its bodies can move (conservative advancement: Σ_j ρ_j |Δq_j|; for a self pair only the
joints between its bodies); only the pairs of windows that could come below the limit are
bounded sample by sample (forward kinematics of the capsules they need): by how far each capsule
really moved from either anchor and, for the surface, by the semiconcave chord bound between the
anchors (no surface query), measured where still below. coal computes the exact signed distance
(penetration) of every candidate below the margin (against the surface's grid mesh only where
its bounds disagree), its point distance to that mesh where the surface bends too much for its
own bounds, and :func:`closest` the closest pair over every sample (branch and bound, within
:data:`CLOSEST_TOL`).
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from .kinematics import joint_points

if TYPE_CHECKING:
    from .cell import CellConfig
    from .placement import MoldBox
    from .robot import RobotModel

__all__ = [
    "Capsule",
    "Box",
    "CollisionModel",
    "CollisionReport",
    "build_collision_model",
    "check_samples",
    "sample_distances",
    "capsule_segments",
    "closest_points",
    "closest",
    "contact_mask",
    "cell_collision_model",
    "ARM_CAPSULES",
]

#: The link arm (link_2): its plate's mid-plane from the arm's plane along the A2 axis (−y), its
#: long edges' capsules from the A2–A3 line in the arm's plane (±z) and their radius, m.
_LINK_ARM_Y = 0.205
_LINK_ARM_EDGE = 0.075
_LINK_ARM_R = 0.08
#: Arm capsules of the KR 210 R2700 extra: (name, joint index (0 = base), p0, p1 in that joint's
#: frame, radius). Envelopes of the published outline, not the exact castings. The URDF's frames: A2 at x = 0.35 of link_1, A3 at x = 1.15 of link_2, A4 at
#: z = −0.041 of link_3, A5 at x = 1.2 of link_4, flange at x = 0.215 of link_5.
ARM_CAPSULES: tuple[tuple[str, int, tuple[float, float, float], tuple[float, float, float], float], ...] = (
    ("base_link", 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.25), 0.30),  # foot, ~0.6 m across
    ("link_1", 1, (0.0, 0.0, -0.20), (0.35, 0.0, 0.0), 0.25),  # carousel up to A2
    # the link arm A2–A3 is a plate beside the arm's plane, on the −y side of the A2 axis: its
    # faces 0.16 and 0.24 m from that plane, ±0.15 m tall in it (ROS-Industrial kuka_experimental
    # kuka_kr210_support, meshes/kr210r2700extra/visual/link_2.dae, vertices in link_2's frame;
    # docs/design.md). Two capsules along its long edges envelop it (one round capsule around
    # it would reach the forearm's path: A3 folds to +155° with the forearm passing beside it)
    ("link_2", 2, (0.0, -_LINK_ARM_Y, _LINK_ARM_EDGE), (1.15, -_LINK_ARM_Y, _LINK_ARM_EDGE), _LINK_ARM_R),
    ("link_2b", 2, (0.0, -_LINK_ARM_Y, -_LINK_ARM_EDGE), (1.15, -_LINK_ARM_Y, -_LINK_ARM_EDGE), _LINK_ARM_R),
    ("link_3", 3, (-0.40, 0.0, -0.041), (0.20, 0.0, -0.041), 0.20),  # arm housing, A4–A6 motors behind A3
    ("link_4", 4, (0.25, 0.0, 0.0), (1.20, 0.0, 0.0), 0.12),  # forearm to A5
    ("link_5", 5, (0.0, 0.0, 0.0), (0.13, 0.0, 0.0), 0.09),  # in-line wrist A5–flange
)
#: Pairs further apart than this (m) beyond the margin are only bounded, not measured exactly.
REPORT_RANGE = 0.1
#: A mold box at most this tall (m) is a flat mold: the box is the mold, checked against the head.
FLAT_MOLD = 0.01
#: Default table under a curved mold: this far (m) below its lowest waypoint (a flat laminate
#: lies on the table); ``[collision] table`` gives the real one.
CURVED_TABLE_DROP = 0.1
#: Body name of the AFP head.
HEAD = "head"
#: Name of the compaction roller's capsule.
ROLLER = "roller"
#: Body name of the mold surface.
SURFACE = "mold surface"
#: Grid step (m) at which the mold surface's heights, slopes and curvatures are tabulated.
SURFACE_STEP = 0.005
#: A capsule's axis is bounded against the mold surface at its ends; where the spacing loses
#: more than the tolerance, the interval with the lowest bound is cut in four, up to this often.
SURFACE_REFINE = 4
#: Radii (m) of the curvature maps of a surface body (the largest upward bending within a radius
#: of a node; see SurfaceBody); the last map is the whole footprint's.
SURFACE_CURVATURE_RADII = (0.02, 0.03, 0.05, 0.07, 0.1, 0.14, 0.2, 0.28, 0.4, 0.56)
#: The surface distance of a capsule is exact to this (m) where it matters (below the cutoff):
#: its lower and upper bounds are refined until they are this close.
SURFACE_TOL = 2e-4
#: Smallest curvature bound used (1/m): a flat or convex neighbourhood is bounded by this gently
#: curved paraboloid (a numerically safe stand-in for the tangent plane; ≤ 0.01 mm at 0.15 m).
_LAMBDA_MIN = 1e-3


@dataclass(frozen=True, eq=False)
class SurfaceBody:
    """The mold surface as a collision body: the solid below a height field z = f(x, y)
    (laminate frame) over its footprint ``lo``–``hi`` (xy, m), f the mold's own surface (the
    quintic :class:`~layla_planner.surface.HeightField`), tabulated at the nodes of a grid of
    :data:`SURFACE_STEP`.

    Distances (:meth:`point_bounds`) are a lower and an upper bound of the true signed distance,
    equal (to about 0.05 mm) wherever the surface within that distance bends up by less than
    1/distance (always over convex or flat parts). For a point p: a foot x₀ near its closest
    point (Newton steps on the tabulated f, snapped to a node, where f, ∇f are exact) gives the
    upper bound U = |p − (x₀, f(x₀))| (a point of the surface). Every surface point closer than
    U lies within U of p in xy, and there f ≤ Q, the paraboloid of revolution
    f(x₀) + ∇f(x₀)·δ + ½λ|δ|² (Taylor, λ the largest Hessian eigenvalue within that radius, from
    the maps ``lam`` dilated by :data:`SURFACE_CURVATURE_RADII`): the distance from p to the solid
    below Q (a cubic, solved in closed form) is the lower bound. Outside the footprint the
    nearest footprint point's bound is combined with the xy distance o to it:
    √(o² + max(d, 0)²). A capsule's axis is bounded at points along it: between two points a
    and b (bounds l_a, l_b, δ apart) the 1-Lipschitz distance stays above (l_a + l_b − δ)/2.

    Attributes:
        T: (4, 4) laminate frame in the robot base frame.
        lo, hi: (2,) footprint, m (laminate xy).
        z: (nx, ny) heights at the grid nodes lo + step·(i, j), m.
        step: grid step, m.
        radii: (L,) dilation radii of ``lam`` (m; the last: the whole footprint).
        lam: (L, nx, ny) largest upward bending (Hessian eigenvalue, 1/m, ≥ 0) within radii[l] of
            node (i, j), with a margin for the values between nodes.
        nodes: (nx, ny, 6) f, fx, fy, fxx, fxy, fyy at the nodes (m, 1, 1/m).
        top: highest point of the surface over the footprint, m.
        slack: bound of the surface's distance from its grid mesh (:meth:`mesh`), m.
        surface: the height field itself (laminate frame), or None.
    """

    T: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    z: np.ndarray
    step: float
    radii: np.ndarray
    lam: np.ndarray
    nodes: np.ndarray
    top: float
    slack: float = 0.0
    surface: Any = None

    def mesh(self):
        """The grid as a coal triangle mesh (BVH), base frame, built on first use (for viewers
        and cross-checks; the checks use :meth:`point_bounds`)."""
        m = self.__dict__.get("_mesh")
        if m is None:
            import coal

            v, tris = self.grid_mesh()
            m = coal.BVHModelOBBRSS()
            m.beginModel(len(tris), len(v))
            m.addVertices(np.ascontiguousarray(v))
            m.addTriangles(np.ascontiguousarray(tris, dtype=np.int64))
            m.endModel()
            self.__dict__["_mesh"] = m
        return m

    def grid_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid as triangles: vertices (n, 3) in the base frame (m) and triangles (m, 3)
        (vertex indices) — what :meth:`mesh` measures against and the viewer draws."""
        nx, ny = self.z.shape
        gx = self.lo[0] + self.step * np.arange(nx)
        gy = self.lo[1] + self.step * np.arange(ny)
        X, Y = np.meshgrid(gx, gy, indexing="ij")
        v = np.column_stack((X.ravel(), Y.ravel(), self.z.ravel())) @ self.T[:3, :3].T + self.T[:3, 3]
        i = (np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None, :]).ravel()
        tris = np.concatenate((np.column_stack((i, i + ny, i + 1)), np.column_stack((i + 1, i + ny, i + ny + 1))))
        return v, tris

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_mesh"}  # coal's BVH is rebuilt

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Heights (n,) of the surface at xy (n, 2) (laminate frame, m; clamped to the
        footprint): the height field's own, or the grid's (bilinear) without it."""
        c = np.clip(np.asarray(xy, float).reshape(-1, 2), self.lo, self.hi)
        if self.surface is not None:
            return np.asarray(self.surface.evaluate(c, 0)[0], float)
        return self._interp(c, 1)[0]

    def _interp(self, xy: np.ndarray, rows: int = 6) -> np.ndarray:
        """Bilinear interpolation (rows, n) of the node table's first ``rows`` rows (f, fx, fy,
        fxx, fxy, fyy) at xy (n, 2) in the footprint."""
        u = (xy - self.lo) / self.step
        nx, ny = self.z.shape
        i0 = np.minimum(np.maximum(u[:, 0].astype(int), 0), nx - 2)
        i1 = np.minimum(np.maximum(u[:, 1].astype(int), 0), ny - 2)
        a = np.clip(u[:, 0] - i0, 0.0, 1.0)
        b = np.clip(u[:, 1] - i1, 0.0, 1.0)
        k = i0 * ny + i1
        N = self.nodes_t[:rows]  # (rows, nx·ny)
        n00, n01, n10, n11 = N[:, k], N[:, k + 1], N[:, k + ny], N[:, k + ny + 1]
        return (n00 + (n01 - n00) * b) * (1 - a) + (n10 + (n11 - n10) * b) * a

    @cached_property
    def height_maps(self) -> np.ndarray:
        """(L, nx·ny): the highest node within ``radii[l]`` + one step of each node (m; a square
        window, the last the whole grid) — with ``slack``, above the surface within ``radii[l]``
        (xy) of any point whose nearest node that is."""
        from scipy.ndimage import maximum_filter

        z = self.z
        maps = [maximum_filter(z, size=2 * int(np.ceil(r / self.step)) + 3, mode="nearest") for r in self.radii[:-1]]
        maps.append(np.full_like(z, z.max()))
        return np.array(maps).reshape(len(self.radii), -1)

    @cached_property
    def edge_top(self) -> float:
        """Highest point of the surface along the footprint's edge (m, laminate z; the grid's
        edge nodes plus ``slack``): the top of the solid's walls."""
        z = self.z
        return float(max(z[0].max(), z[-1].max(), z[:, 0].max(), z[:, -1].max())) + self.slack

    @cached_property
    def nodes_t(self) -> np.ndarray:
        """The node table as (6, nx·ny) rows (f, fx, fy, fxx, fxy, fyy), for gathering."""
        return np.ascontiguousarray(self.nodes.reshape(-1, 6).T)

    def point_bounds(self, p_lam: np.ndarray, newton: int = 3, exact_below=None):
        """Lower and upper bounds (n,), (n,) of the signed distance (m; −: below the surface,
        inside the mold) of points p_lam (n, 3) (laminate frame); see the class docstring.
        ``exact_below`` (m, scalar or (n,)): where the lower bound is below it and the bounds
        still disagree by more than :data:`SURFACE_TOL` (the surface bends up more than
        1/distance nearby), coal's distance to the grid mesh bounds them (:meth:`mesh_bounds`)."""
        p = np.asarray(p_lam, float).reshape(-1, 3)
        c = np.clip(p[:, :2], self.lo, self.hi)
        px, py, z = p[:, 0], p[:, 1], p[:, 2]
        out = np.hypot(px - c[:, 0], py - c[:, 1])
        x = c.copy()
        for _ in range(newton):  # the foot of the closest point (Newton on ½|p − (x, f(x))|²)
            f, fx, fy, fxx, fxy, fyy = self._interp(x)
            rz = z - f
            b1 = px - x[:, 0] + fx * rz
            b2 = py - x[:, 1] + fy * rz
            a11, a12, a22 = 1.0 + fx * fx - rz * fxx, fx * fy - rz * fxy, 1.0 + fy * fy - rz * fyy
            det = a11 * a22 - a12 * a12
            gn = (a11 <= 0.0) | (det <= 1e-9 * a11 * a22)  # beyond the focal distance: Gauss-Newton
            if gn.any():
                a11 = np.where(gn, 1.0 + fx * fx, a11)
                a12 = np.where(gn, fx * fy, a12)
                a22 = np.where(gn, 1.0 + fy * fy, a22)
                det = a11 * a22 - a12 * a12
            x[:, 0] += (a22 * b1 - a12 * b2) / det
            x[:, 1] += (a11 * b2 - a12 * b1) / det
            np.clip(x, self.lo, self.hi, out=x)
        nx, ny = self.z.shape
        i0 = np.minimum(np.maximum(np.rint((x[:, 0] - self.lo[0]) / self.step).astype(int), 0), nx - 1)
        i1 = np.minimum(np.maximum(np.rint((x[:, 1] - self.lo[1]) / self.step).astype(int), 0), ny - 1)
        k = i0 * ny + i1
        x0, y0 = self.lo[0] + self.step * i0, self.lo[1] + self.step * i1
        f0, g1, g2 = self.nodes_t[0, k], self.nodes_t[1, k], self.nodes_t[2, k]
        # upper bound: the surface point at the node
        ub = np.sqrt((px - x0) ** 2 + (py - y0) ** 2 + (z - f0) ** 2)
        # every closer surface point is within ub of p in xy (and p_c's within less of c): within
        # ub + |p − x₀| of the node
        reach = ub + np.hypot(px - x0, py - y0)
        level = np.minimum(np.searchsorted(self.radii, reach), len(self.radii) - 1)
        lam = np.maximum(self.lam.reshape(len(self.radii), -1)[level, k], _LAMBDA_MIN)
        # Q = f0 + g·δ + ½λ|δ|² = z_v + ½λ|x − x_v|²: its vertex x_v, z_v
        xv, yv = x0 - g1 / lam, y0 - g2 / lam
        zv = f0 - 0.5 * (g1 * g1 + g2 * g2) / lam
        model = np.stack((xv, yv, zv, lam, self.radii[level], x0, y0, f0), axis=1)
        lb = self.model_bounds(model, p, c, out)
        # a bend far off (a steep feature beyond the point's own neighbourhood) weakens λ: the
        # closest point is either within a smaller disk D(p, ρ) — where a smaller λ holds — or
        # at least ρ away; each smaller map bounds the distance by min(ρ, its paraboloid's)
        off = np.hypot(px - x0, py - y0)
        # a smaller map serves where its radius less off still holds the ball (≥ ub − tol: no
        # more than the maps between reach − tol and reach, almost never one), largest first
        lmin = np.searchsorted(self.radii, reach - SURFACE_TOL)
        todo = np.flatnonzero((lmin < level) & (ub - lb > SURFACE_TOL))
        drop = 1
        while len(todo):
            lv = level[todo] - drop
            todo, lv = todo[lv >= lmin[todo]], lv[lv >= lmin[todo]]
            keep = ub[todo] - lb[todo] > SURFACE_TOL
            use, lv = todo[keep], lv[keep]
            drop += 1
            if not len(use):
                continue
            rad = self.radii[lv] - off[use]
            lam_s = np.maximum(self.lam.reshape(len(self.radii), -1)[lv, k[use]], _LAMBDA_MIN)
            g1s, g2s = g1[use], g2[use]
            ms = np.stack(
                (
                    x0[use] - g1s / lam_s,
                    y0[use] - g2s / lam_s,
                    f0[use] - 0.5 * (g1s * g1s + g2s * g2s) / lam_s,
                    lam_s,
                    np.full(len(use), np.inf),
                    x0[use],
                    y0[use],
                    f0[use],
                ),
                axis=1,
            )
            small = self.model_bounds(ms, p[use], c[use], out[use])
            lb[use] = np.maximum(lb[use], np.minimum(rad, small))
        # whatever the bending: the surface within ρ of p_c (in xy) is below the highest node
        # within ρ of its nearest node (+ a step, + slack between nodes), the rest ρ away
        kc = np.rint((c - self.lo) / self.step).astype(int)
        kc = np.minimum(np.maximum(kc[:, 0], 0), nx - 1) * ny + np.minimum(np.maximum(kc[:, 1], 0), ny - 1)
        lh = np.max(np.minimum(self.radii[:, None], z[None, :] - self.height_maps[:, kc] - self.slack), axis=0)
        lb = np.where(lh > 0.0, np.maximum(lb, np.hypot(out, np.maximum(lh, 0.0))), lb)
        if exact_below is not None:
            weak = np.flatnonzero((lb < exact_below) & (ub - lb > SURFACE_TOL))
            if len(weak):
                ml, mu = self.mesh_bounds(p[weak])
                lb[weak] = np.maximum(lb[weak], ml)
                ub[weak] = np.minimum(ub[weak], mu)
        return lb, ub

    def rough_bounds(self, p_lam: np.ndarray, nodes: bool = False):
        """Cheap lower and upper bounds (n,), (n,) of the signed distance (m) of points p_lam
        (n, 3) (laminate frame), whatever the bending: the surface point at the node nearest to
        p_c (p's xy clipped to the footprint, o from it) is the upper bound; the solid within
        ρ_l of p_c (xy) lies below the height map H_l there (:attr:`height_maps`, + ``slack``),
        and a point of it between ρ_(l−1) and ρ_l from p_c is at least
        √(o² + ρ_(l−1)² + max(z − H_l, 0)²) from p (the footprint is convex: p_c is its nearest
        point to p), so the smallest of those over the rings (ρ_(−1) = 0; the last map is the
        whole footprint's) is the lower bound — or z − H_0 where p may be inside the mold. With
        ``nodes``, also the index (n,) of that nearest node (in the flattened grid)."""
        p = np.asarray(p_lam, float).reshape(-1, 3)
        c = np.clip(p[:, :2], self.lo, self.hi)
        z = p[:, 2]
        o2 = (p[:, 0] - c[:, 0]) ** 2 + (p[:, 1] - c[:, 1]) ** 2
        nx, ny = self.z.shape
        i0 = np.minimum(np.maximum(np.rint((c[:, 0] - self.lo[0]) / self.step).astype(int), 0), nx - 1)
        i1 = np.minimum(np.maximum(np.rint((c[:, 1] - self.lo[1]) / self.step).astype(int), 0), ny - 1)
        k = i0 * ny + i1
        ub = np.sqrt(
            (p[:, 0] - self.lo[0] - self.step * i0) ** 2
            + (p[:, 1] - self.lo[1] - self.step * i1) ** 2
            + (z - self.nodes_t[0, k]) ** 2
        )
        h = z[None, :] - self.height_maps[:, k] - self.slack  # (L, n)
        ring = np.min(o2[None, :] + self.ring_inner2[:, None] + np.maximum(h, 0.0) ** 2, axis=0)
        lb = np.where((o2 > 0.0) | (h[0] > 0.0), np.sqrt(ring), h[0])
        return (lb, ub, k) if nodes else (lb, ub)

    @cached_property
    def ring_inner2(self) -> np.ndarray:
        """(L,) squared inner radii of the rings of :meth:`rough_bounds` (0, radii[0]², …), m²."""
        return np.concatenate(([0.0], self.radii[:-1] ** 2))

    def mesh_bounds(self, p_lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (n,), (n,) of the signed distance (m) of points p_lam (n, 3)
        (laminate frame) from coal's distance d to the grid mesh (:meth:`mesh`; a few µs a
        point), whatever the surface's bending. The surface lies within ``slack`` of the mesh:
        the top of the solid is between d − slack and d + slack from p. Its walls (over the
        footprint's edge, up to the surface there) are at least o from a point outside the
        footprint (o its xy distance from it), and none is closer than the surface's edge when
        p is above the edge's highest point (:attr:`edge_top`); a point inside the footprint
        above the surface is closer to the surface than to any wall. −inf, inf where p is in
        the footprint and not clearly above the surface."""
        import coal

        p = np.asarray(p_lam, float).reshape(-1, 3)
        c = np.clip(p[:, :2], self.lo, self.hi)
        o = np.hypot(p[:, 0] - c[:, 0], p[:, 1] - c[:, 1])
        lb, ub = np.full(len(p), -np.inf), np.full(len(p), np.inf)
        use = np.flatnonzero((o > 0.0) | (p[:, 2] > self._interp(c, 1)[0] + 2.0 * self.slack))
        if not len(use):
            return lb, ub
        pts = p[use] @ self.T[:3, :3].T + self.T[:3, 3]
        mesh, ball, at, eye = self.mesh(), coal.Sphere(_BALL), coal.Transform3s(), coal.Transform3s()
        req, res = coal.DistanceRequest(), coal.DistanceResult()
        d = np.empty(len(use))
        for i, x in enumerate(pts):
            at.setTranslation(x)
            res.clear()
            d[i] = coal.distance(ball, at, mesh, eye, req, res) + _BALL
        ou, zu = o[use], p[use, 2]
        wall = np.where((ou > 0.0) & (zu < self.edge_top), ou, np.inf)
        lb[use] = np.minimum(d - self.slack, wall)
        ub[use] = d + self.slack
        return lb, ub

    def model_bounds(
        self, model: np.ndarray, p: np.ndarray, c: np.ndarray | None = None, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Lower bounds (n,) of the signed distance of points p (n, 3) (laminate frame) from the
        paraboloids ``model`` (n, 8) of :meth:`point_bounds` (vertex x, y, z, λ, the radius the
        λ holds within, the node x, y, f): valid for any point within that radius of the node
        (and then tight for points near the one it was made for); −inf where not."""
        xv, yv, zv, lam, rad, x0, y0, f0 = model.T
        px, py, z = p[:, 0], p[:, 1], p[:, 2]
        if c is None:
            c = np.clip(p[:, :2], self.lo, self.hi)
            out = np.hypot(px - c[:, 0], py - c[:, 1])
        ok = np.sqrt((px - x0) ** 2 + (py - y0) ** 2 + (z - f0) ** 2) + np.hypot(px - x0, py - y0) <= rad
        h = z - zv
        rho = np.hypot(c[:, 0] - xv, c[:, 1] - yv)
        above = h - 0.5 * lam * rho * rho  # z − Q(c): p_c above the paraboloid when ≥ 0
        lb = np.where(above >= 0.0, _paraboloid_distance(rho, np.maximum(h, 0.0), lam) - 1e-9, above)
        o = np.flatnonzero(out > 0.0)
        if len(o):  # outside the footprint: the nearest footprint point's bound, or p's own
            rp = np.hypot(px[o] - xv[o], py[o] - yv[o])
            hp = h[o]
            own = np.where(
                hp >= 0.5 * lam[o] * rp * rp, _paraboloid_distance(rp, np.maximum(hp, 0.0), lam[o]) - 1e-9, 0.0
            )
            lb[o] = np.maximum(np.hypot(out[o], np.maximum(lb[o], 0.0)), own)
        return np.where(ok, lb, -np.inf)


#: Radius (m) of the ball coal measures a point's distance to the grid mesh with.
_BALL = 1e-9


def _paraboloid_distance(rho: np.ndarray, h: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Distance (n,) from points at radius ``rho`` ≥ 0 from the axis and height ``h`` above the
    vertex of the paraboloid z = ½λr² (λ > 0, 1/m), at or above it (h ≥ ½λρ²): in the meridian
    plane, the smallest of (r − ρ)² + (½λr² − h)² at the real roots r of its derivative, the
    cubic x³ + 2(1 − H)x − 2P = 0 in x = λr (P = λρ, H = λh), in closed form, one Newton step
    polishing each root."""
    P, H = lam * rho, lam * h
    A = 2.0 * (1.0 - H)
    A3 = A / 3.0
    disc = P * P + A3 * A3 * A3
    u = np.cbrt(P + np.sqrt(np.maximum(disc, 0.0)))
    # one real root x = u + v, v = −A/(3u): for A > 0 as 2P/(u² + A/3 + v²) (no cancellation)
    pos = u > 0.0
    v = -A3 / np.where(pos, u, 1.0)
    x = np.where(A > 0.0, 2.0 * P / np.where(pos, u * u + A3 + v * v, 1.0), u + v)
    x = np.where(pos | (A <= 0.0), x, 0.0)
    x = x - (x * x * x + A * x - 2.0 * P) / np.maximum(3.0 * x * x + A, 1e-300) * (3.0 * x * x + A > 1e-12)
    phi = (x - P) ** 2 + (0.5 * x * x - H) ** 2
    three = np.flatnonzero(disc < 0.0)  # three real roots (beyond the focus: A < 0)
    if len(three):
        a3, p3, h3 = A[three], P[three], H[three]
        m = 2.0 * np.sqrt(-a3 / 3.0)
        th = np.arccos(np.clip(-3.0 * p3 / a3 * np.sqrt(-3.0 / a3), -1.0, 1.0)) / 3.0
        for k in range(3):
            r = m * np.cos(th - 2.0 * np.pi * k / 3.0)
            den = 3.0 * r * r + a3
            r = r - np.where(np.abs(den) > 1e-12, (r * r * r + a3 * r - 2.0 * p3) / np.where(den == 0.0, 1.0, den), 0.0)
            phi[three] = np.minimum(phi[three], (r - p3) ** 2 + (0.5 * r * r - h3) ** 2)
    return np.sqrt(phi) / lam


def surface_body(surface, T: np.ndarray, lo, hi, step: float = SURFACE_STEP) -> SurfaceBody:
    """The :class:`SurfaceBody` of a height field ``surface`` (anything with ``evaluate(xy,
    order)`` as :class:`layla_planner.surface.HeightField`, laminate frame) over the footprint
    lo–hi (xy, m), the laminate frame at T (4, 4) in the base frame."""
    from scipy.ndimage import maximum_filter, minimum_filter

    lo, hi = np.asarray(lo, float)[:2], np.asarray(hi, float)[:2]
    nx, ny = (np.maximum(np.ceil((hi - lo) / step), 1).astype(int) + 1).tolist()
    gx = lo[0] + step * np.arange(nx)
    gy = lo[1] + step * np.arange(ny)
    xy = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    vals = np.stack(surface.evaluate(xy, 2), axis=-1).reshape(nx, ny, 6)
    fxx, fxy, fyy = vals[..., 3], vals[..., 4], vals[..., 5]
    up = 0.5 * (fxx + fyy) + np.sqrt(0.25 * (fxx - fyy) ** 2 + fxy * fxy)  # largest Hessian eigenvalue
    # between nodes: the largest of the cell's corners plus half their spread (the eigenvalue of
    # a quintic varies smoothly over 5 mm; the spread bounds its change across a cell)
    hi3, lo3 = maximum_filter(up, size=3, mode="nearest"), minimum_filter(up, size=3, mode="nearest")
    up = np.maximum(hi3 + 0.5 * (hi3 - lo3), 0.0)
    radii = np.array([*SURFACE_CURVATURE_RADII, np.inf])
    lam = [maximum_filter(up, size=2 * int(np.ceil(r / step)) + 3, mode="nearest") for r in SURFACE_CURVATURE_RADII]
    lam.append(np.full_like(up, up.max()))
    z = vals[..., 0]
    # the grid mesh's triangles interpolate f linearly: off it by at most step²/4·(|fxx| + |fyy| +
    # 2|fxy|) (generous), the largest over the cells round each node
    slack = 0.25 * step * step * float(maximum_filter(np.abs(fxx) + np.abs(fyy) + 2 * np.abs(fxy), size=3).max())
    for a in (z, vals, *lam):
        a.setflags(write=False)
    return SurfaceBody(
        np.asarray(T, float),
        lo,
        lo + step * (np.array([nx, ny]) - 1),
        z,
        float(step),
        radii,
        np.array(lam),
        vals,
        float(z.max()),
        slack,
        surface,
    )


def _surface_bounds(
    cm: CollisionModel,
    P0: np.ndarray,
    P1: np.ndarray,
    cutoff: float | np.ndarray = np.inf,
    tol: float = SURFACE_TOL,
    points: bool = False,
):
    """Lower and upper bounds (K, S), (K, S) of the signed distances (m) of the capsules
    ``cm.surf_caps`` at segments P0, P1 (K, C, 3) to the mold surface (:func:`_surface_capsule`;
    ``cutoff`` a scalar or per pair (K, S));
    with ``points`` also the lower bounds (K, S, len(_AXIS_POINTS)) of their axis points' and
    the capsules' upper bounds (K, S) of their distance to the grid mesh (``mesh_up`` of
    :func:`_surface_capsule`)."""
    K, S = len(P0), len(cm.surf_caps)
    lb, ub, mu = np.full((K, S), np.inf), np.full((K, S), np.inf), np.full((K, S), np.inf)
    pl = np.full((K, S, len(_AXIS_POINTS)), np.inf)
    if cm.surface is not None and K and S:  # every capsule at every sample in one pass
        c = cm.surf_caps
        n = np.broadcast_to(np.arange(S), (K, S)).ravel()
        cut = np.broadcast_to(np.asarray(cutoff, float), (K, S)).ravel()
        out = _surface_capsule(cm, n, P0[:, c].reshape(-1, 3), P1[:, c].reshape(-1, 3), cut, tol, points=True)
        lb, ub, pl, mu = out[0].reshape(K, S), out[1].reshape(K, S), out[2].reshape(K, S, -1), out[3].reshape(K, S)
    return (lb, ub, pl, mu) if points else (lb, ub)


def _surface_capsule(
    cm: CollisionModel,
    n,
    P0: np.ndarray,
    P1: np.ndarray,
    cutoff: float | np.ndarray = np.inf,
    tol: float = SURFACE_TOL,
    points: bool = False,
):
    """Lower and upper bounds (m,), (m,) of the signed distance (m) to the mold surface of the
    capsule ``cm.surf_caps[n]`` (n: one index, or one per row (m,)) with its axis at P0–P1
    (m, 3) (base frame; ``cutoff`` a scalar or one per row): within ``tol`` of
    each other where the lower one is below ``cutoff`` (the axis bounded at its ends, then at 4,
    16, … points where the spacing loses more than that; see SurfaceBody); the capsule's
    distance to the box the mold lies in (footprint, below the surface's top) where that is
    ``cutoff`` or more (the upper bound inf). With ``points``, also lower bounds (m,
    len(_AXIS_POINTS)) of the distances of the axis's points at :data:`_AXIS_POINTS` (not less
    the radius) and ``mesh_up`` (m,): an upper bound of the capsule's distance to the grid mesh
    (:meth:`SurfaceBody.mesh`), the smallest of coal's distances from its axis points to that
    mesh less the radius (inf where none was asked) — coal's capsule distance to the mesh is no
    larger (:func:`_surface_exact` need not ask it where this less the slack is at most the
    lower bound)."""
    sb = cm.surface
    R, t = sb.T[:3, :3], sb.T[:3, 3]
    A, B = (P0 - t) @ R, (P1 - t) @ R
    K = len(A)
    r, L = (np.broadcast_to(x[np.asarray(n)], (K,)) for x in cm.surf_dims)  # radius, axis length per row
    # the mold lies in the box over the footprint up to the surface's top (its bottom far below):
    # the capsule is at least as far from it as its axis's bounding box (its lowest end above
    # the top, its xy extent beside the footprint), and as its midpoint less half its length
    lo_, hi_ = np.minimum(A, B), np.maximum(A, B)
    gx = np.maximum(np.maximum(sb.lo[0] - hi_[:, 0], lo_[:, 0] - sb.hi[0]), 0.0)
    gy = np.maximum(np.maximum(sb.lo[1] - hi_[:, 1], lo_[:, 1] - sb.hi[1]), 0.0)
    gz = lo_[:, 2] - sb.top
    low = np.where(
        (gx > 0.0) | (gy > 0.0) | (gz > 0.0), np.sqrt(gx * gx + gy * gy + np.maximum(gz, 0.0) ** 2), gz
    )  # inside the box, a point is at most as deep as it is below the top
    ctr = np.array([*(0.5 * (sb.lo + sb.hi)), sb.top - 5.0])
    half = np.array([*(0.5 * (sb.hi - sb.lo)), 5.0])
    e = np.abs(0.5 * (A + B) - ctr) - half
    mid = np.sqrt(_dot3(np.maximum(e, 0.0), np.maximum(e, 0.0))) + np.minimum(e.max(axis=1), 0.0) - 0.5 * L
    low = np.maximum(low, mid) - r
    lb, ub = low.copy(), np.full(K, np.inf)
    pl = np.repeat((low + r)[:, None], len(_AXIS_POINTS), axis=1)
    mesh_up = np.full(K, np.inf)
    near = np.flatnonzero(low < cutoff)
    if not len(near):
        return (lb, ub, pl, mesh_up) if points else (lb, ub)
    cutoff = np.broadcast_to(np.asarray(cutoff, float), (K,))[near]  # per near row
    # points along the axis, closer near its ends (where the closest point usually is); then the
    # interval with the lowest tent is cut in 4, up to SURFACE_REFINE times, where the tent loses
    # more than ``tol`` below the points' bounds
    An, Bn = A[near], B[near]
    rn, Ln = r[near], L[near]
    nn = len(near)
    uu = _AXIS_POINTS
    pts = (An[:, None, :] + uu[None, :, None] * (Bn - An)[:, None, :]).reshape(-1, 3)
    spacing = np.diff(uu)[None, :] * Ln[:, None]
    # the rough bounds of every point first (height maps, nearest node); then, at the ends of
    # the intervals that could hold the closest point (below the cutoff and more than ``tol``
    # below the smallest upper bound), the surface's own (point_bounds); where it bends too much
    # for those, the grid mesh's distance at such ends still loose: first, per capsule, the one
    # with the smallest upper bound (the likely closest), then the others still below the
    # target or below the lower bound coal gave (its bounds are 2 × slack apart, which may be
    # more than ``tol``: an interval at or above that bound does not lower the capsule's)
    lo0, up0, kn = sb.rough_bounds(pts, nodes=True)
    lo0, up0 = lo0.reshape(nn, -1), up0.reshape(nn, -1)
    exact = np.zeros((nn, len(uu)), bool)  # the surface's own bounds taken (or passed over)
    asked = np.zeros((nn, len(uu)), bool)  # coal's taken
    coal_d = np.full(nn, np.inf)  # the smallest distance coal gave from an axis point to the mesh
    coal_rounds = 0
    for _ in range(6):
        tents = _axis_tents(lo0, spacing)
        up_min = up0.min(axis=1)
        # the surface's own bounds wherever an interval is below the smallest upper bound by more
        # than a quarter of ``tol`` (they are cheap: the capsule's bound then loses little to
        # the rough ones); coal's where by more than ``tol``
        short = tents < np.minimum(cutoff + rn, up_min - 0.25 * tol)[:, None]
        ends = np.zeros((nn, len(uu)), bool)
        ends[:, :-1] |= short
        ends[:, 1:] |= short
        sel = np.flatnonzero((ends & ~exact).ravel())
        if not len(sel):
            target = np.minimum(cutoff + rn, up_min - tol)
            if coal_rounds:
                target = np.minimum(target, np.where(asked, lo0, np.inf).min(axis=1))
            short = tents < target[:, None]
            ends = np.zeros((nn, len(uu)), bool)
            ends[:, :-1] |= short
            ends[:, 1:] |= short
        if len(sel):
            exact.ravel()[sel] = True
            # where the surface within twice the distance bends up by more than 1/distance its
            # own bounds would not hold (the point is beyond the focal distance): coal's instead
            d = up0.ravel()[sel]
            lev = np.minimum(np.searchsorted(sb.radii, 2.0 * d), len(sb.radii) - 1)
            beyond = (sb.lam.reshape(len(sb.radii), -1)[lev, kn[sel]] * d > 1.0) & (lo0.ravel()[sel] > 0.0)
            sel = sel[~beyond]
            if not len(sel):
                continue
            ls, us = sb.point_bounds(pts[sel])
        else:
            cand = ends & (up0 - lo0 > tol) & ~asked
            if not coal_rounds:
                first = np.flatnonzero(cand.any(axis=1))
                pick = np.zeros_like(cand)
                pick[first, np.argmin(np.where(cand[first], up0[first], np.inf), axis=1)] = True
                cand = pick
            sel = np.flatnonzero(cand.ravel())
            if not len(sel) or coal_rounds == 2:
                break
            ls, us = sb.mesh_bounds(pts[sel])
            np.minimum.at(coal_d, sel // len(uu), us - sb.slack)
            asked.ravel()[sel] = True
            coal_rounds += 1
        lo0.ravel()[sel] = np.maximum(lo0.ravel()[sel], ls)
        up0.ravel()[sel] = np.minimum(up0.ravel()[sel], us)
    else:
        tents = _axis_tents(lo0, spacing)
    pl[near] = np.maximum(pl[near], lo0)
    best_p = lo0.min(axis=1)  # smallest point bound so far
    up = up0.min(axis=1)
    j0 = np.argmin(tents, axis=1)
    i0 = np.arange(nn)
    act = tents[i0, j0]
    rest = np.where(np.arange(tents.shape[1])[None, :] == j0[:, None], np.inf, tents).min(axis=1)
    ua, ub_ = uu[j0], uu[j0 + 1]  # the active interval (axis fraction)
    ea, eb = lo0[i0, j0], lo0[i0, j0 + 1]  # the point bounds at its ends
    rows = np.arange(len(near))
    for _ in range(SURFACE_REFINE):
        now = np.minimum(act[rows], rest[rows])
        # refined where it matters (below the cutoff), is loose, and the spacing is what loses
        rows = rows[
            (now - rn[rows] < cutoff[rows])
            & (up[rows] - now > tol)
            & (now < best_p[rows] - tol)
            & (act[rows] <= rest[rows])
        ]
        if not len(rows):
            break
        w = ub_[rows] - ua[rows]
        f = ua[rows, None] + w[:, None] * np.array([0.25, 0.5, 0.75])[None, :]  # (n, 3)
        P_ = An[rows, None, :] + f[..., None] * (Bn[rows] - An[rows])[:, None, :]
        below = np.minimum(cutoff[rows] + rn[rows], up[rows] + 0.25 * w * Ln[rows])
        lp, upp = sb.point_bounds(P_.reshape(-1, 3), exact_below=np.repeat(below, 3))
        lp, upp = lp.reshape(-1, 3), upp.reshape(-1, 3)
        ends = np.column_stack((ea[rows], lp, eb[rows]))
        tents = _axis_bound(ends[:, :-1], ends[:, 1:], (0.25 * w * Ln[rows])[:, None])  # (n, 4)
        j = np.argmin(tents, axis=1)
        i = np.arange(len(rows))
        others = np.where(np.arange(4)[None, :] == j[:, None], np.inf, tents).min(axis=1)
        rest[rows] = np.minimum(rest[rows], others)
        act[rows] = tents[i, j]
        best_p[rows] = np.minimum(best_p[rows], lp.min(axis=1))
        up[rows] = np.minimum(up[rows], upp.min(axis=1))
        # the new active interval and its end bounds
        new_a = ua[rows] + 0.25 * w * j
        ua[rows], ub_[rows] = new_a, new_a + 0.25 * w
        ea[rows], eb[rows] = ends[i, j], ends[i, j + 1]
    lb[near] = np.maximum(low[near], np.minimum(act, rest) - rn)
    ub[near] = up - rn
    mesh_up[near] = coal_d - rn
    return (lb, ub, pl, mesh_up) if points else (lb, ub)


def _surface_exact(
    cm: CollisionModel, n: int, P0: np.ndarray, P1: np.ndarray, req=None, res=None, bounds=None, mesh_up=np.inf
) -> float:
    """The signed distance (m) of capsule ``cm.surf_caps[n]`` at segments P0, P1 (C, 3) to the
    mold surface: its bounds (:func:`_surface_capsule`, or ``bounds`` (lower, upper) already
    measured) where they agree to :data:`SURFACE_TOL` or it is in the mold; else coal's
    distance to the surface's grid mesh, less its ``slack`` (never below the lower bound) —
    not asked where ``mesh_up`` (an upper bound of that distance: ``mesh_up`` of
    :func:`_surface_capsule`) less the slack is at most the lower bound: coal's could not raise
    it (only by its own GJK tolerance, by which it overestimates)."""
    c = int(cm.surf_caps[n])
    if bounds is None:
        lb, ub, _, mu = _surface_capsule(cm, n, P0[c][None], P1[c][None], points=True)
        bounds, mesh_up = (float(lb[0]), float(ub[0])), float(mu[0])
    lo, up = float(bounds[0]), float(bounds[1])
    if up - lo <= SURFACE_TOL or up <= 0.0 or mesh_up - cm.surface.slack <= lo:
        return lo
    import coal

    req = req or coal.DistanceRequest()
    res = res or coal.DistanceResult()
    res.clear()
    shape = cm.geometry.geometryObjects[c].geometry
    d = float(coal.distance(shape, _capsule_transform(P0[c], P1[c]), cm.surface.mesh(), coal.Transform3s(), req, res))
    return max(lo, d - cm.surface.slack) if d > 0.0 else lo


#: Where along a capsule's axis (fraction) its distance to the surface is first bounded.
_AXIS_POINTS = np.array([0.0, 1 / 8, 1 / 4, 1 / 2, 3 / 4, 7 / 8, 1.0])


def _axis_tents(lo: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Lower bounds (n, A − 1) of the distance over each interval between neighbouring axis
    points whose distances are at least lo (n, A), ``spacing`` (n, A − 1) apart: each interval's
    :func:`_axis_bound`, or that of the interval two points long containing it (skipping the
    point between: a loose bound there does not spoil the interval), the larger."""
    m = lo.shape[1] - 1
    if m < 2:
        return _axis_bound(lo[:, :-1], lo[:, 1:], spacing)
    both = _axis_bound(  # the intervals and the two-point ones, in one pass
        np.concatenate((lo[:, :-1], lo[:, :-2]), axis=1),
        np.concatenate((lo[:, 1:], lo[:, 2:]), axis=1),
        np.concatenate((spacing, spacing[:, :-1] + spacing[:, 1:]), axis=1),
    )
    t, two = both[:, :m], both[:, m:]
    t[:, :-1] = np.maximum(t[:, :-1], two)
    t[:, 1:] = np.maximum(t[:, 1:], two)
    return t


def _tent(a, b, delta):
    """Lower bound of a 1-Lipschitz function between two points ``delta`` apart where it is at
    least a and b there."""
    return np.where(np.abs(a - b) <= delta, 0.5 * (a + b - delta), np.minimum(a, b))


def _axis_bound(a, b, delta):
    """Lower bound of the distance to a closed set along a segment ``delta`` long whose ends are
    at least a and b from it: the tent (:func:`_tent`, the distance is 1-Lipschitz) and, where
    that is some m > 0, the semiconcave bound — along a line the distance less t²δ²/(2m) is
    concave (see :func:`_surface_between`), so it is at least (1 − t)a + tb − t(1 − t)δ²/(2m)
    at the fraction t, whose smallest value over [0, 1] is taken (loses δ²/(8m) where a = b,
    against the tent's δ/2)."""
    tent = _tent(a, b, delta)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        c = delta * delta / (2.0 * tent)
        t = np.clip((c - (b - a)) / (2.0 * c), 0.0, 1.0)
        g = a + t * (b - a - c) + c * t * t
    return np.where((tent > 0.0) & np.isfinite(g), np.maximum(tent, g), tent)


def _frozen(a: np.ndarray) -> np.ndarray:
    """``a``, read-only (a model's cached arrays are shared by every check)."""
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Capsule:
    """A moving body: the points within ``radius`` of the segment p0–p1 (m, in joint ``joint``'s
    frame after its rotation; 0 is the robot base)."""

    name: str
    joint: int
    p0: np.ndarray
    p1: np.ndarray
    radius: float


@dataclass(frozen=True)
class Box:
    """A fixed box in the robot base frame: centre ``c`` (3,), axes ``R`` (3, 3) (columns),
    half extents ``h`` (3,), m."""

    name: str
    c: np.ndarray
    R: np.ndarray
    h: np.ndarray


@dataclass(frozen=True, eq=False)
class CollisionModel:
    """Constant collision description of a cell (see the module docstring).

    Attributes:
        robot: the kinematic model the capsules ride on.
        capsules: moving bodies, arm, head, then the roller.
        boxes: fixed bodies (table, mold, obstacles), base frame.
        self_pairs: (P, 2) capsule index pairs checked against each other (adjacent filtered).
        box_pairs: (Q, 2) (capsule, box) index pairs.
        contact_pairs: (Q + S,) bool: the pair is skipped on ``contact`` samples (head vs mold).
        margin: a pair closer than this (m) is a collision (0: touching).
        geometry: the same bodies as a ``pinocchio.GeometryModel`` (coal shapes; boxes on the
            universe joint), with the checked pairs as its collision pairs; built when first
            asked for (only a check with a candidate below the margin needs coal).
        rho: (C, 6) bound on the distance of any point of capsule c from joint j's axis (m):
            a joint step Δq_j moves it at most ρ_cj |Δq_j|.
        surface: the mold surface as a body (:class:`SurfaceBody`) or None; checked against
            the capsules ``surf_caps`` (S,) — pairs Q … Q + S − 1 of the body–fixed distances.
    """

    robot: RobotModel
    capsules: tuple[Capsule, ...]
    boxes: tuple[Box, ...]
    self_pairs: np.ndarray
    box_pairs: np.ndarray
    contact_pairs: np.ndarray
    margin: float
    rho: np.ndarray = field(repr=False)
    surface: SurfaceBody | None = field(default=None, repr=False)
    surf_caps: np.ndarray = field(default_factory=lambda: np.zeros(0, int), repr=False)

    @cached_property
    def rho_pairs(self) -> np.ndarray:
        """(P, 6) bound on how much a joint step moves the bodies of each self pair one against the
        other: a step Δq_j changes the pair's distance by at most ρ_pj |Δq_j|. Only the joints
        between the two bodies count (those before both move them together): the downstream
        body's ρ from the upstream body's joint on."""
        out = np.zeros((len(self.self_pairs), 6))
        for n, (a, b) in enumerate(self.self_pairs):
            ja, jb = self.capsules[a].joint, self.capsules[b].joint
            lo_, hi_ = (a, b) if ja <= jb else (b, a)
            j0 = self.capsules[lo_].joint
            out[n, j0:] = self.rho[hi_, j0:]
        return out

    @cached_property
    def radii(self) -> np.ndarray:
        """(C,) the capsules' radii, m."""
        return _frozen(np.array([c.radius for c in self.capsules], float))

    @cached_property
    def surf_dims(self) -> tuple[np.ndarray, np.ndarray]:
        """Radius and axis length (S,), (S,) of the capsules checked against the surface (m)."""
        caps = [self.capsules[int(c)] for c in self.surf_caps]
        return (
            np.array([c.radius for c in caps], float),
            np.array([float(np.linalg.norm(c.p1 - c.p0)) for c in caps], float),
        )

    @cached_property
    def segment_map(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For :func:`_segments`: the joint frame (index 0–5) carrying each moving capsule's
        p0, then each one's p1 (2m,), those ends (2m, 3) in that frame, the moving capsules
        (m,) and those on the base (n,), and the base ones' ends (2, n, 3) (fixed)."""
        moving = np.array([c for c, cap in enumerate(self.capsules) if cap.joint > 0], int)
        fixed = np.array([c for c, cap in enumerate(self.capsules) if cap.joint == 0], int)
        frame = np.array([self.capsules[c].joint - 1 for c in moving] * 2, int)
        H = np.array([self.capsules[c].p0 for c in moving] + [self.capsules[c].p1 for c in moving], float)
        ends = np.array([[self.capsules[c].p0 for c in fixed], [self.capsules[c].p1 for c in fixed]], float)
        ends = ends.reshape(2, len(fixed), 3)
        out = (frame, H.reshape(-1, 3), moving, fixed, ends)
        for a in out:
            a.setflags(write=False)
        return out

    @cached_property
    def fixed_caps(self) -> np.ndarray:
        """(Q + S,) the capsule of each body–fixed pair (boxes, then the surface)."""
        return _frozen(np.concatenate((self.box_pairs[:, 0], self.surf_caps)).astype(int))

    @cached_property
    def geometry(self) -> Any:
        import coal
        import pinocchio as pin

        gm = pin.GeometryModel()
        for cap in self.capsules:
            gm.addGeometryObject(
                pin.GeometryObject(
                    cap.name,
                    cap.joint,
                    _capsule_placement(cap),
                    coal.Capsule(cap.radius, float(np.linalg.norm(cap.p1 - cap.p0))),
                )
            )
        for b in self.boxes:
            gm.addGeometryObject(pin.GeometryObject(b.name, 0, pin.SE3(b.R, b.c), coal.Box(*(2.0 * b.h))))
        C = len(self.capsules)
        for a, b in self.self_pairs:
            gm.addCollisionPair(pin.CollisionPair(int(a), int(b)))
        for a, b in self.box_pairs:
            gm.addCollisionPair(pin.CollisionPair(int(a), C + int(b)))
        return gm

    @cached_property
    def box_c(self) -> np.ndarray:
        return _frozen(np.array([b.c for b in self.boxes], float).reshape(-1, 3))

    @cached_property
    def box_R(self) -> np.ndarray:
        return _frozen(np.array([b.R for b in self.boxes], float).reshape(-1, 3, 3))

    @cached_property
    def box_h(self) -> np.ndarray:
        return _frozen(np.array([b.h for b in self.boxes], float).reshape(-1, 3))

    def pair_of(self, j: int) -> tuple[str, str]:
        """Names of pair ``j`` of :func:`sample_distances` (self pairs first, then body–box)."""
        P = len(self.self_pairs)
        return self.pair_names("self", j) if j < P else self.pair_names("box", j - P)

    def box_of(self, j: int) -> Box | None:
        """The fixed box of pair ``j`` of :func:`sample_distances` (None: a self pair)."""
        P = len(self.self_pairs)
        return None if j < P or j - P >= len(self.box_pairs) else self.boxes[int(self.box_pairs[j - P, 1])]

    def pair_names(self, kind: str, k: int) -> tuple[str, str]:
        if kind == "self":
            a, b = self.self_pairs[k]
            return self.capsules[a].name, self.capsules[b].name
        if k >= len(self.box_pairs):
            return self.capsules[int(self.surf_caps[k - len(self.box_pairs)])].name, SURFACE
        a, b = self.box_pairs[k]
        return self.capsules[a].name, self.boxes[b].name


@dataclass(frozen=True)
class CollisionReport:
    """Result of :func:`check_samples`.

    Attributes:
        ok: no pair closer than the margin at any sample.
        index: first colliding sample (None when ok).
        pair: names of the colliding bodies at ``index`` (or of the closest pair when ok).
        distance: signed distance of that pair at ``index`` (< margin; negative: penetration
            depth), m; when ok: the smallest distance found (at ``closest_index``), m.
        closest_index: sample of the smallest distance over the whole motion.
        checked_exact: number of coal distance queries made.
    """

    ok: bool
    index: int | None
    pair: tuple[str, str]
    distance: float
    closest_index: int
    checked_exact: int = 0

    def describe(self, t: np.ndarray | None = None, s: np.ndarray | None = None) -> str:
        """One line: the pair, the sample (time, arc length when given) and the distance."""
        i = self.index if self.index is not None else self.closest_index
        where = f"sample {i}"
        if t is not None:
            where += f" (t = {float(t[i]):.3f} s"
            where += f", arc length {float(s[i]) * 1e3:.1f} mm)" if s is not None else ")"
        if self.ok:
            return f"closest {self.pair[0]}–{self.pair[1]} {self.distance * 1e3:.1f} mm at {where}"
        return f"{self.pair[0]} collides with {self.pair[1]} at {where}: {gap_text(self.distance)}"


def gap_text(d: float) -> str:
    """A colliding pair's signed distance ``d`` (m, under the margin) in words: the penetration
    depth, or how far apart the pair still is; under 0.1 mm to two significant digits (not
    "penetration 0.0 mm")."""
    x = abs(float(d)) * 1e3
    mm = f"{x:.1f} mm" if x >= 0.1 else f"{x:.2g} mm"
    return f"penetration {mm}" if d < 0 else f"{mm} apart, under the margin"


# --------------------------------------------------------------------------------------------
# building
# --------------------------------------------------------------------------------------------
def _box_from_bounds(name: str, lo, hi, T: np.ndarray) -> Box:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"{name}: box needs xmin ymin zmin xmax ymax zmax with max > min, got {lo}, {hi}")
    c = T[:3, :3] @ (0.5 * (lo + hi)) + T[:3, 3]
    return Box(name, c, T[:3, :3].copy(), 0.5 * (hi - lo))


def _boxes_around_mesh(name: str, path: str, T: np.ndarray) -> list[Box]:
    """Oriented boxes whose union holds every triangle of the mesh file ``path`` (m, in the frame
    ``T`` maps to the base frame), base frame, all named ``name`` (:func:`_mesh_boxes`)."""
    return [Box(name, T[:3, :3] @ c + T[:3, 3], T[:3, :3] @ R, h) for c, R, h in _mesh_boxes(str(path), _mtime(path))]


def _mtime(path: str) -> float:
    import os

    try:
        return os.stat(path).st_mtime
    except OSError:
        return 0.0


#: A mesh obstacle is checked as at most this many boxes.
MESH_MAX_BOXES = 24
#: A box is split in two only if its halves' boxes take at most this share of its volume.
MESH_SPLIT_GAIN = 0.7
#: A mesh obstacle's triangles are first cut to edges of at most this (m) to be split finely.
MESH_SPLIT_EDGE = 0.1
#: Each box's extents are counted this much larger when volumes are compared (m): a flat panel
#: has no volume, and a box is not worth splitting to gain less than this all round.
MESH_SPLIT_PAD = 0.01


def _obb(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, axes (columns) and half extents of the smallest oriented box around ``points``
    (n, 3), with 1 µm more all round: every point inside despite rounding (and a flat set, a
    fence panel, gets a thin box)."""
    import trimesh

    to_origin, extents = trimesh.bounds.oriented_bounds(points)
    box_T = np.linalg.inv(to_origin)
    return box_T[:3, 3].copy(), box_T[:3, :3].copy(), 0.5 * np.asarray(extents, float) + 1e-6


@functools.lru_cache(maxsize=32)
def _mesh_boxes(path: str, _mtime: float) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]:
    """A mesh file's triangles as oriented boxes (centre, axes as columns, half extents), in the
    mesh's frame; read once per file version (``_mtime``: its modification time).

    One box around a non-convex mesh — an L-shaped fence, a frame, a creel with its bays — holds
    the space it surrounds, where the robot works. So the triangles (cut to edges of at most
    ``MESH_SPLIT_EDGE``) are split in two by their centroids at the middle of one of the box's
    axes (the longest that gains), and each half gets its own box around its triangles'
    vertices, as long as the halves' boxes take at most ``MESH_SPLIT_GAIN`` of the box's volume
    (extents padded by ``MESH_SPLIT_PAD``); the biggest box first, to at most
    ``MESH_MAX_BOXES``. A convex solid (a crate, a cylinder) stays one box. Every triangle lies
    in the box of its vertices, so the union holds the whole mesh: conservative, the distances
    those to the boxes.
    """
    import trimesh

    from .surface import load_mesh

    mesh = load_mesh(path, "obstacle mesh")
    # long triangles (a wall's face is two) would each keep a whole wall in either half
    verts, faces = trimesh.remesh.subdivide_to_size(
        np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), MESH_SPLIT_EDGE, max_iter=20
    )
    verts, faces = np.asarray(verts, float), np.asarray(faces, np.int64)
    centroids = verts[faces].mean(axis=1)

    def volume(h: np.ndarray) -> float:
        return float(np.prod(2.0 * h + 2.0 * MESH_SPLIT_PAD))

    def node(tri: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        return tri, _obb(verts[np.unique(faces[tri])])

    def split(tri, box) -> list | None:
        """The two halves that gain (their boxes), or None."""
        c, R, h = box
        if len(tri) < 2:
            return None
        for axis in np.argsort(-h):  # the longest axis first; a corner's box may be diagonal
            along = (centroids[tri] - c) @ R[:, axis]
            cut = 0.5 * (along.min() + along.max())
            halves = [node(tri[along <= cut]), node(tri[along > cut])]
            if len(halves[0][0]) and len(halves[1][0]):
                if sum(volume(b[2]) for _, b in halves) <= MESH_SPLIT_GAIN * volume(h):
                    return halves
        return None

    # the biggest box that gains is split first, until MESH_MAX_BOXES or none gains
    leaves = [node(np.arange(len(faces)))]
    final: list = []
    while leaves and len(leaves) + len(final) < MESH_MAX_BOXES:
        leaves.sort(key=lambda n: -volume(n[1][2]))
        tri, box = leaves.pop(0)
        halves = split(tri, box)
        if halves is None:
            final.append((tri, box))
        else:
            leaves += halves
    out = tuple(box for _, box in final + leaves)
    for box in out:
        for a in box:
            a.flags.writeable = False
    return out


def build_collision_model(
    robot: RobotModel,
    head: tuple[np.ndarray, np.ndarray, float],
    boxes: list[Box],
    margin: float = 0.0,
    contact_boxes: tuple[str, ...] = ("mold", "table"),
    skip: tuple[tuple[str, str], ...] = (),
    surface: SurfaceBody | None = None,
    roller: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> CollisionModel:
    """The collision model of the arm (:data:`ARM_CAPSULES`), a head capsule ``(p0, p1, radius)``
    in ``tool0`` and fixed ``boxes`` (base frame). Pairs of the head with ``contact_boxes`` are
    skipped on contact samples; ``skip`` (body, box) pairs are not checked at all. ``surface``:
    the mold surface as a body, checked against every moving capsule at every sample (no
    contact skip: the head housing ends above the roller). ``roller``: the roller's capsule in
    ``tool0``, checked against the obstacles and the arm; the mold, its surface and the table it
    presses the tow onto are the roller check's (:mod:`layla_planner.roller`) and the lifts'."""
    caps, self_pairs, rho = _moving_bodies(robot, head, roller)
    skip = tuple(skip) + tuple((ROLLER, b.name) for b in boxes if b.name in ("mold", "table"))
    C = len(caps)
    box_pairs = np.array(
        [(a, b) for a in range(C) for b in range(len(boxes)) if (caps[a].name, boxes[b].name) not in skip], dtype=int
    ).reshape(-1, 2)
    contact = np.array([caps[a].name == HEAD and boxes[b].name in contact_boxes for a, b in box_pairs], bool)
    surf_caps = np.array(
        [c for c in range(C) if caps[c].joint > 0 and caps[c].name != ROLLER and surface is not None], int
    )
    contact = np.concatenate((contact, np.zeros(len(surf_caps), bool)))
    return CollisionModel(
        robot, caps, tuple(boxes), self_pairs, box_pairs, contact, float(margin), rho, surface, surf_caps
    )


def _moving_bodies(robot: RobotModel, head, roller=None) -> tuple[tuple[Capsule, ...], np.ndarray, np.ndarray]:
    """The capsules (arm, then head, then the roller if given), the self pairs checked and ρ of a
    robot and tool: the part of a model that does not depend on the boxes, made once per robot
    and tool (the planner builds a model per course, for its own mold box). Arrays read-only."""
    hp0, hp1, hr = head
    key: tuple = (tuple(np.asarray(hp0, float).tolist()), tuple(np.asarray(hp1, float).tolist()), float(hr))
    if roller is not None:
        key += (
            tuple(np.asarray(roller[0], float).tolist()),
            tuple(np.asarray(roller[1], float).tolist()),
            float(roller[2]),
        )
    per_robot = _MOVING.setdefault(robot, {})
    if key in per_robot:
        return per_robot[key]
    caps = [Capsule(n, j, np.asarray(a, float), np.asarray(b, float), float(r)) for n, j, a, b, r in ARM_CAPSULES]
    f2t = robot.flange_to_tool0
    for name, body in ((HEAD, head), (ROLLER, roller)):  # given in tool0, held in the flange's frame
        if body is not None:
            p0, p1, r = body
            caps.append(
                Capsule(
                    name,
                    6,
                    f2t[:3, :3] @ np.asarray(p0, float) + f2t[:3, 3],
                    f2t[:3, :3] @ np.asarray(p1, float) + f2t[:3, 3],
                    float(r),
                )
            )
    C = len(caps)
    # adjacent bodies touch at their joint by construction: the pairs filtered once, here
    self_pairs = np.array(
        [(a, b) for a in range(C) for b in range(a + 1, C) if abs(caps[a].joint - caps[b].joint) > 1], dtype=int
    ).reshape(-1, 2)
    # ρ: chain bound of every capsule axis point's distance from each upstream joint origin (a
    # capsule's distances are its axis segment's less the radius: the axis is what moves); about
    # its own joint, the exact distance from that axis (0 for the head on A6's axis: it turns in
    # itself)
    step = np.linalg.norm(robot.joint_origins[:, :3, 3], axis=1)  # |origin of joint i in joint i−1|
    rho = np.zeros((C, 6))
    for c, cap in enumerate(caps):
        reach = max(np.linalg.norm(cap.p0), np.linalg.norm(cap.p1))
        for j in range(1, cap.joint + 1):
            rho[c, j - 1] = reach + float(np.sum(step[j : cap.joint]))
        if cap.joint > 0:
            ax = robot.joint_axes[cap.joint - 1]
            rho[c, cap.joint - 1] = max(float(np.linalg.norm(np.cross(ax, p))) for p in (cap.p0, cap.p1))
    for arr in (self_pairs, rho, *(x for cap in caps for x in (cap.p0, cap.p1))):
        arr.setflags(write=False)
    per_robot[key] = out = (tuple(caps), self_pairs, rho)
    return out


_MOVING: "weakref.WeakKeyDictionary[RobotModel, dict]" = weakref.WeakKeyDictionary()


def _capsule_placement(cap: Capsule):
    """SE3 of coal's capsule (axis z, centred) for the segment p0–p1 in its joint frame."""
    import pinocchio as pin

    d = cap.p1 - cap.p0
    z = d / np.linalg.norm(d)
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.column_stack((x, np.cross(z, x), z))
    return pin.SE3(R, 0.5 * (cap.p0 + cap.p1))


def cell_collision_model(
    cell: CellConfig, box: MoldBox | None, robot: RobotModel | None = None, surface=None
) -> CollisionModel:
    """The collision model of a cell laying on the mold ``box`` (None: no mold, table around the
    laminate frame origin): head from ``[collision]``, table, mold box, ``[[obstacle]]`` boxes.
    ``surface``: the mold's surface (a :class:`~layla_planner.surface.HeightField`, laminate
    frame: ``Mold.surface`` from ``--mold``/``[mold] mesh`` or reconstructed); for a curved mold
    it replaces the mold box as the mold's body (:class:`SurfaceBody` over the box's footprint),
    checked against the head too."""
    robot = robot or cell.robot_model()
    col = cell.collision
    base_T_lam = cell.laminate_matrix()
    boxes: list[Box] = []
    if box is not None:
        lo, hi, table_z = np.asarray(box.lo, float), np.asarray(box.hi, float), float(box.table_z)
    else:
        lo, hi, table_z = np.zeros(3), np.zeros(3), 0.0
    flat = box is None or float(hi[2] - min(lo[2], table_z)) <= FLAT_MOLD
    if col.table is not None:
        boxes.append(_box_from_bounds("table", col.table[:3], col.table[3:], base_T_lam))
    else:
        m = col.table_margin
        if not flat:  # the surface continues below the lowest waypoint (the lifts follow it)
            table_z -= CURVED_TABLE_DROP
        boxes.append(
            _box_from_bounds(
                "table",
                (lo[0] - m, lo[1] - m, table_z - col.table_thickness),
                (hi[0] + m, hi[1] + m, table_z),
                base_T_lam,
            )
        )
    sb = None
    if surface is not None and box is not None and not flat:
        sb = surface_body(surface, base_T_lam, lo, hi)
    if box is not None and sb is None:
        hi_m = hi.copy()
        # a flat laminate's box is one ply thick: give it the table's top as its bottom
        lo_m = np.array([lo[0], lo[1], min(lo[2], table_z)])
        hi_m = np.maximum(hi_m, lo_m + 1e-6)
        boxes.append(_box_from_bounds("mold", lo_m, hi_m, base_T_lam))
    for ob in cell.obstacle:
        T = base_T_lam if ob.frame == "laminate" else np.eye(4)
        if ob.mesh:
            boxes.extend(_boxes_around_mesh(f"obstacle '{ob.name}'", ob.mesh, T))
        else:
            boxes.append(_box_from_bounds(f"obstacle '{ob.name}'", ob.box[:3], ob.box[3:], T))
    z_top = float(cell.tcp.xyz[2]) - col.head_clearance - col.head_radius
    head = (
        np.array([0.0, 0.0, col.head_start]),
        np.array([0.0, 0.0, max(z_top, col.head_start + 1e-3)]),
        col.head_radius,
    )
    # the roller: its axis across the course, its bottom line through the TCP (the TCP frame's z
    # points into the mold), as wide as the roller (an envelope: its round ends reach a radius
    # further, where the fork holds it)
    proc = cell.process
    T = cell.tcp_matrix()
    centre = T[:3, 3] + T[:3, :3] @ np.array([0.0, 0.0, -proc.roller_radius])
    half = T[:3, :3] @ np.array([0.0, 0.5 * proc.roller_width, 0.0])
    roller = (centre - half, centre + half, proc.roller_radius)
    # a curved mold's box is a bounding box: the head rides inside it wherever the surface is
    # low, so only a flat mold's (a slab: the mold itself) is checked against the head
    return build_collision_model(
        robot, head, boxes, col.margin, skip=() if flat else ((HEAD, "mold"),), surface=sb, roller=roller
    )


def contact_mask(phase: np.ndarray, s: np.ndarray, extension: float) -> np.ndarray:
    """Samples where the roller is on the mold: the deposit and its tangential extensions
    (arc length within ``extension`` m of the deposit's ends). ``phase`` as in
    :mod:`layla_planner.trajectory` (1: deposit)."""
    from .trajectory import DEPOSIT

    s = np.asarray(s, float)
    dep = np.asarray(phase) == DEPOSIT
    if not dep.any():
        return np.zeros(len(s), bool)
    s0, s1 = float(s[dep].min()), float(s[dep].max())
    return (s >= s0 - extension - 1e-9) & (s <= s1 + extension + 1e-9)


# --------------------------------------------------------------------------------------------
# distances (NumPy screen)
# --------------------------------------------------------------------------------------------
def _candidates() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Index tables of :func:`_seg_box`: region sign combos (26, 3), their active axes, and the
    15 pairs of the six lines ±(a_i + b_i t) − h_i."""
    import itertools

    S = np.array([c for c in itertools.product((-1, 0, 1), repeat=3) if any(c)], float)
    pairs = np.array(list(itertools.combinations(range(6), 2)))
    return S, (S != 0).astype(float), pairs[:, 0], pairs[:, 1]


_S, _ACTIVE, _LU, _LV = _candidates()


def _segments(cm: CollisionModel, q: np.ndarray, caps=None) -> tuple[np.ndarray, np.ndarray]:
    """World segment ends (K, C, 3) of every capsule (of ``caps`` only: the others' rows are
    left as allocated, not computed) at joint values q (K, 6): each moving capsule's joint
    frame [R | t] times its homogeneous ends (:func:`~layla_planner.kinematics.joint_points`:
    the chain only up to the last joint those capsules ride on, no frames stored; no BLAS: a
    threaded matrix product spins on a loaded machine)."""
    K, C = len(q), len(cm.capsules)
    frame, H, moving, fixed, ends = cm.segment_map
    m = len(moving)
    P0, P1 = np.empty((K, C, 3)), np.empty((K, C, 3))
    if caps is None:
        mv, cols = moving, np.arange(2 * m)
        P0[:, fixed], P1[:, fixed] = ends[0], ends[1]
    else:
        want = np.zeros(C, bool)
        want[caps] = True
        at = np.flatnonzero(want[moving])
        mv, cols = moving[at], np.concatenate((at, at + m))
        fx = np.flatnonzero(want[fixed])
        P0[:, fixed[fx]], P1[:, fixed[fx]] = ends[0][fx], ends[1][fx]
    out = joint_points(cm.robot, q, frame[cols], H[cols])  # (K, 2n, 3): each capsule's p0, then p1
    n = len(mv)
    P0[:, mv], P1[:, mv] = out[:, :n], out[:, n:]
    return P0, P1


def _nonzero2(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the set entries of a 2-D mask, in row-major order: what
    ``np.nonzero`` gives, about ten times faster on a (K, pairs) mask (NumPy's 2-D nonzero is
    ~90 µs on 1242 × 40, its flat one ~9)."""
    return np.divmod(np.flatnonzero(mask), max(mask.shape[1], 1))


def _dot3(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise dot product over the last axis (length 3), summed in index order: the same
    value as ``np.sum(u * v, axis=-1)`` without a reduction over a 3-long axis (slow in NumPy)."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def _seg_seg(p1, q1, p2, q2) -> np.ndarray:
    """Distance between segments p1–q1 and p2–q2 (..., 3) (Ericson, Real-Time Collision Detection 5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = _dot3(d1, d1)
    e = _dot3(d2, d2)
    f = _dot3(d2, r)
    c = _dot3(d1, r)
    b = _dot3(d1, d2)
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-12, np.clip((b * f - c * e) / den, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a, 0.0, 1.0), s))
        t = np.clip(t, 0.0, 1.0)
    w = p1 + d1 * s[..., None] - p2 - d2 * t[..., None]
    return np.sqrt(_dot3(w, w))


def _seg_box(P0: np.ndarray, P1: np.ndarray, c: np.ndarray, R: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Signed distance (n,) (m, −: penetration depth of the deepest point) of segments P0–P1
    (n, 3) to boxes with centres c (n, 3), axes R (n, 3, 3) (columns) and half extents h (n, 3).

    Exact: along the segment p(t) = a + b t (box frame) the signed distance is convex and
    piecewise smooth, so its minimum over t ∈ [0, 1] is at an end, where an axis enters or leaves
    the slab |p_i| ≤ h_i, at the stationary point of one of the 26 quadratic pieces outside, or
    where two of the six planes' distances cross inside; all 49 are evaluated at once."""
    d0, d1 = P0 - c, P1 - P0
    a = d0[..., 0:1] * R[:, 0] + d0[..., 1:2] * R[:, 1] + d0[..., 2:3] * R[:, 2]  # (n, 3)
    b = d1[..., 0:1] * R[:, 0] + d1[..., 1:2] * R[:, 1] + d1[..., 2:3] * R[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        slab = np.concatenate(((h - a) / b, (-h - a) / b), axis=-1)  # (n, 6)
        num = (b * a) @ _ACTIVE.T - (b * h) @ _S.T
        piece = -num / ((b * b) @ _ACTIVE.T)  # (n, 26)
        al = np.concatenate((a - h, -a - h), axis=-1)
        be = np.concatenate((b, -b), axis=-1)
        cross = (al[..., _LV] - al[..., _LU]) / (be[..., _LU] - be[..., _LV])  # (n, 15)
    ends = np.broadcast_to(np.array([0.0, 1.0]), a.shape[:-1] + (2,))
    t = np.concatenate((ends, slab, piece, cross), axis=-1)
    t = np.clip(np.nan_to_num(t, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)  # (n, 49)
    # per axis (n, 49): the distance outside the slab of each candidate point
    l0, l1, l2 = (np.abs(a[:, i : i + 1] + b[:, i : i + 1] * t) - h[:, i : i + 1] for i in range(3))
    o0, o1, o2 = np.maximum(l0, 0.0), np.maximum(l1, 0.0), np.maximum(l2, 0.0)
    sd = np.sqrt(o0 * o0 + o1 * o1 + o2 * o2) + np.minimum(np.maximum(np.maximum(l0, l1), l2), 0.0)
    return sd.min(axis=-1)


def _lower_bounds(
    cm: CollisionModel,
    P0: np.ndarray,
    P1: np.ndarray,
    cutoff: float | np.ndarray = np.inf,
    skip: np.ndarray | None = None,
    upper: bool = False,
):
    """Distances (K, P) of the self pairs and lower bounds (K, Q + S) of the capsule–box and
    capsule–surface signed distances (−: penetration) at the samples of P0, P1 (K, C, 3): exact
    (the surface's to :data:`SURFACE_TOL`) where a bound (for a box the segment midpoint's signed
    distance less half the segment and the radius) is below ``cutoff`` (m; a scalar or per
    sample and body–fixed pair (K, Q + S)), that bound
    elsewhere; ``inf`` where ``skip`` (K, Q + S) is set (pairs the caller does not check at that
    sample: not measured at all). With ``upper``, also the surface pairs' upper bounds (K, S)
    (``inf`` where not measured), their axis points' lower bounds (K, S, len(_AXIS_POINTS)) and
    their upper bounds of the distance to the grid mesh (K, S) (``mesh_up`` of
    :func:`_surface_capsule`)."""
    r = cm.radii
    sp = cm.self_pairs
    d_self = _seg_seg(P0[:, sp[:, 0]], P1[:, sp[:, 0]], P0[:, sp[:, 1]], P1[:, sp[:, 1]]) - (r[sp[:, 0]] + r[sp[:, 1]])
    Q = len(cm.box_pairs)
    cut = np.broadcast_to(np.asarray(cutoff, float), (len(P0), Q + len(cm.surf_caps)))
    d_box = _box_bounds(cm, P0, P1, cut[..., :Q], None if skip is None else np.asarray(skip)[..., :Q])
    u_surf = np.full((len(P0), len(cm.surf_caps)), np.inf)
    p_surf = np.full((len(P0), len(cm.surf_caps), len(_AXIS_POINTS)), np.inf)
    m_surf = np.full((len(P0), len(cm.surf_caps)), np.inf)
    if cm.surface is not None:
        d_surf, u_surf, p_surf, m_surf = _surface_bounds(cm, P0, P1, cut[..., Q:], points=True)
        d_box = np.concatenate((d_box, d_surf), axis=1)
    return (d_self, d_box, u_surf, p_surf, m_surf) if upper else (d_self, d_box)


def _box_bounds(cm: CollisionModel, P0, P1, cutoff, skip: np.ndarray | None) -> np.ndarray:
    """The capsule–box part (K, Q) of :func:`_lower_bounds` (``cutoff`` a scalar or (K, Q))."""
    r = cm.radii
    caps, bi = cm.box_pairs[:, 0], cm.box_pairs[:, 1]
    c, R, h = cm.box_c[bi], cm.box_R[bi], cm.box_h[bi]
    A, B = P0[:, caps], P1[:, caps]  # (K, Q, 3)
    half = 0.5 * np.linalg.norm(B - A, axis=-1)
    # the ends in the box's frame
    da, db = A - c, B - c
    ea = [da[..., 0] * R[:, 0, i] + da[..., 1] * R[:, 1, i] + da[..., 2] * R[:, 2, i] for i in range(3)]
    eb = [db[..., 0] * R[:, 0, i] + db[..., 1] * R[:, 1, i] + db[..., 2] * R[:, 2, i] for i in range(3)]
    # the signed distance to a box is 1-Lipschitz: the segment's midpoint's, less its half length
    l0, l1, l2 = (np.abs(0.5 * (ea[i] + eb[i])) - h[:, i] for i in range(3))
    o0, o1, o2 = np.maximum(l0, 0.0), np.maximum(l1, 0.0), np.maximum(l2, 0.0)
    d_mid = np.sqrt(o0 * o0 + o1 * o1 + o2 * o2) + np.minimum(np.maximum(np.maximum(l0, l1), l2), 0.0)
    # and at least as far as the segment's bounding box in that frame is from the box
    g0, g1, g2 = (
        np.maximum(np.maximum(np.minimum(ea[i], eb[i]) - h[:, i], -h[:, i] - np.maximum(ea[i], eb[i])), 0.0)
        for i in range(3)
    )
    d_box = np.maximum(d_mid - half, np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)) - r[caps]
    if skip is not None:
        d_box[skip] = np.inf
    near = np.nonzero(d_box < cutoff)
    if len(near[0]):
        q = near[1]
        d_box[near] = _seg_box(A[near], B[near], c[q], R[q], h[q]) - r[caps][q]
    return d_box


def _moved(Fa: np.ndarray, Fb: np.ndarray, Ga: np.ndarray, Gb: np.ndarray) -> np.ndarray:
    """(n, C) how far any axis point of each capsule is between two poses (segment ends Fa, Fb
    and Ga, Gb, (n, C, 3)): the larger of its ends' displacements (a rigid motion moves the
    points of a segment by convex combinations of its ends')."""
    d0, d1 = Fa - Ga, Fb - Gb
    return np.sqrt(np.maximum(_dot3(d0, d0), _dot3(d1, d1)))


def _surface_between(r, F0, F1, G0, G1, H0, H1, s: np.ndarray, l0: np.ndarray, l1: np.ndarray) -> np.ndarray:
    """Lower bounds (n, u) of the distances to the surface of capsules of radii r (u,) with their
    axes at F0–F1 (n, u, 3), between two measured poses G (s = 0) and H (s = 1) of the same rows
    and capsules, from those poses' lower bounds l0, l1 (n, u) — no surface query.

    The distance d to a closed set is semiconcave where it is at least δ: along a straight line
    x(s) = x₀ + sΔ, d(x(s)) − s²|Δ|²/(2δ) is concave (an infimum of |x − y| whose second
    derivatives are at most |Δ|²/δ). Each axis point of the capsule interpolated linearly
    between G and H (its chord) thus stays at least (1 − s)·l0 + s·l1 − s(1 − s)·M²/(2δ) from
    the surface (radius added back; M the larger end displacement G → H, δ the tent of l0, l1
    over M, which bounds d along every chord), and the capsule at F, whose axis points are
    within e (its ends' distances from the chord's) of the chord capsule's, at least that less
    e. −inf where δ ≤ 0 (the chord may touch the surface)."""
    g0, g1, h0, h1 = G0, G1, H0, H1
    sv = s[:, None, None]
    e0 = F0 - (g0 + sv * (h0 - g0))
    e1 = F1 - (g1 + sv * (h1 - g1))
    e = np.sqrt(np.maximum(_dot3(e0, e0), _dot3(e1, e1)))
    m0, m1 = h0 - g0, h1 - g1
    M2 = np.maximum(_dot3(m0, m0), _dot3(m1, m1))
    L0, L1 = l0 + r, l1 + r
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = _tent(L0, L1, np.sqrt(M2))
        sc = s[:, None]
        out = (1.0 - sc) * L0 + sc * L1 - sc * (1.0 - sc) * M2 / (2.0 * delta) - e - r
    return np.where(delta > 0.0, np.nan_to_num(out, nan=-np.inf), -np.inf)


def _axis_between(cm: CollisionModel, n, F0, F1, G0, G1, H0, H1, s, l0, l1) -> np.ndarray:
    """Lower bounds (m,) of surface capsules ``cm.surf_caps[n]`` (n (m,)) at poses F (m, C, 3)
    between two measured poses G (s = 0) and H (s = 1), from the lower bounds l0, l1 (m, A) of
    the distances of their axis points at :data:`_AXIS_POINTS`: the chord bound of
    :func:`_surface_between` for each point on its own (its own displacement and distance: a
    far end that moves much is far), or its distance at G or H less how far it moved, the
    largest; then :func:`_axis_bound` between neighbouring points, the smallest less the
    radius."""
    c = cm.surf_caps[n]
    rows = np.arange(len(c))
    u = _AXIS_POINTS[None, :, None]

    def pts(X0, X1):
        a, b = X0[rows, c], X1[rows, c]
        return a[:, None, :] + u * (b - a)[:, None, :]  # (m, A, 3)

    x, g, h = pts(F0, F1), pts(G0, G1), pts(H0, H1)
    sv = s[:, None]
    e = x - (g + sv[..., None] * (h - g))
    e = np.sqrt(_dot3(e, e))
    d0, d1, dm = x - g, x - h, h - g
    M2 = _dot3(dm, dm)
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = _tent(l0, l1, np.sqrt(M2))
        chord = (1.0 - sv) * l0 + sv * l1 - sv * (1.0 - sv) * M2 / (2.0 * delta) - e
    chord = np.where(delta > 0.0, np.nan_to_num(chord, nan=-np.inf), -np.inf)
    b = np.maximum(chord, np.maximum(l0 - np.sqrt(_dot3(d0, d0)), l1 - np.sqrt(_dot3(d1, d1))))
    r, L = cm.surf_dims[0][n], cm.surf_dims[1][n][:, None]
    return _axis_bound(b[:, :-1], b[:, 1:], np.diff(_AXIS_POINTS)[None, :] * L).min(axis=1) - r


# --------------------------------------------------------------------------------------------
# the check
# --------------------------------------------------------------------------------------------
def check_samples(
    cm: CollisionModel, q: np.ndarray, contact: np.ndarray | None = None, stride: int = 16, closest: bool = True
) -> CollisionReport:
    """Check every sample of a motion q (K, 6) (rad) against the collision model.

    Args:
        cm: the collision model.
        q: joint values, one row per 4 ms sample.
        contact: (K,) bool, samples where the roller is on the mold (:func:`contact_mask`): the
            head–mold pair is not checked there. None: no contact (a transfer, a stop).
        stride: samples per window of the check (:func:`_distances`).
        closest: when ok, report the closest pair over every sample (:func:`closest`: within
            :data:`CLOSEST_TOL`, exact up to :data:`REPORT_RANGE`); False: the check alone (the
            report's distance is then only the smallest bound the check met).

    Returns:
        The first sample (in time) where a pair is closer than ``cm.margin``, with the pair and
        its signed distance (coal's; the surface's own bounds); else ``ok`` with the closest pair.
    """
    import coal

    thr = cm.margin
    q = np.atleast_2d(np.asarray(q, float))
    if closest:  # the closest pair's bounds first: when every one is clear, that is the check too
        V, measured, U, M = _distances(cm, q, contact, REPORT_RANGE, CLOSEST_STRIDE, CLOSEST_TOL)
        if float(V.min(initial=np.inf)) >= thr:  # lower bounds of every checked pair at every sample
            d, j, k = _closest_of(cm, q, V, measured, U, M, REPORT_RANGE, CLOSEST_TOL)
            return CollisionReport(True, None, cm.pair_of(j), d, k, 0)
    V, measured, U, M = _distances(cm, q, contact, thr, stride, None)
    S0 = len(cm.self_pairs) + len(cm.box_pairs)
    cand = np.column_stack(_nonzero2(V < thr))  # measured (exact; the surface's bounds) wherever below the margin
    exact_n = 0
    if len(cand):
        req, res = coal.DistanceRequest(), coal.DistanceResult()
        shapes = [cm.geometry.geometryObjects[i].geometry for i in range(cm.geometry.ngeoms)]
        P = len(cm.self_pairs)
        hit: tuple[float, int] | None = None
        at = -1
        rows = np.unique(cand[:, 0])
        F0, F1 = _segments(cm, q[rows])
        for i, p in cand:  # in time order: the first colliding sample ends it
            i, p = int(i), int(p)
            if hit is not None and i != at:
                break
            n = int(np.searchsorted(rows, i))
            if p >= S0:
                bounds = (float(V[i, p]), float(U[i, p - S0]))
                d = _surface_exact(cm, p - S0, F0[n], F1[n], req, res, bounds, float(M[i, p - S0]))
            else:
                d = _exact(cm, shapes, F0[n], F1[n], "self" if p < P else "box", p if p < P else p - P, req, res)
            exact_n += 1
            if d < thr and (hit is None or d < hit[0]):  # the deepest pair of that sample
                hit, at = (d, p), i
        if hit is not None:
            return CollisionReport(False, at, cm.pair_of(hit[1]), hit[0], at, exact_n)
    if closest:
        d, j, k = globals()["closest"](cm, q, contact)
        return CollisionReport(True, None, cm.pair_of(j), d, k, exact_n)
    k, j = (int(x) for x in np.unravel_index(int(np.argmin(V)), V.shape)) if V.size else (0, 0)
    return CollisionReport(True, None, cm.pair_of(j), float(V[k, j]) if V.size else np.inf, k, exact_n)


#: No sample is closer than :func:`closest`'s distance less this (m).
CLOSEST_TOL = 5e-4
#: Samples per window of :func:`closest` (its anchors: every so many samples, measured).
CLOSEST_STRIDE = 16


def _distances(
    cm: CollisionModel, q, contact, cutoff: float, stride: int, tol: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lower bounds V (K, P + Q + S) of every pair's signed distance at every sample of q (K, 6)
    (self pairs, then body–box, then body–surface; ``inf`` where a pair is not checked: the
    head–mold pairs on ``contact`` samples), which of them are measured (K, P + Q + S) bool, and
    the surface pairs' upper bounds U (K, S) where measured (``inf`` elsewhere) and their upper
    bounds M (K, S) of the distance to the grid mesh (``mesh_up`` of :func:`_surface_capsule`;
    ``inf`` where coal gave none).

    Anchors — every ``stride``-th sample and the last — are measured (exact up to ``cutoff``
    plus the largest move; the surface's to :data:`SURFACE_TOL`, or to the grid mesh's where
    it bends too much for its own bounds). Each window between two anchors is bounded per pair
    by both: the distance changes by at most how far the bodies move (conservative
    advancement: Σ_j ρ_j |Δq_j| summed over the window's steps, so moving from either anchor
    counts), the lowest point of that tent. Where it is below the limit — ``cutoff``, and with
    ``tol`` the smallest distance measured at an anchor less ``tol`` (only the smallest
    distance is wanted: :func:`closest`, whose branch and bound measures what this leaves
    closer than its result less ``tol``); None: below ``cutoff`` (:func:`sample_distances`, the
    check) — the pair is bounded sample by sample (forward kinematics of those samples): a self
    pair measured (exact segment distances), a body–box or body–surface pair by either anchor
    less how far its capsule really moved from or to it and, for the surface, the semiconcave
    chord bound between the anchors (:func:`_surface_between`), measured only where that is
    still below the limit."""
    q = np.atleast_2d(np.asarray(q, float))
    K = len(q)
    contact = np.zeros(K, bool) if contact is None else np.asarray(contact, bool)
    sp, fc = cm.self_pairs, cm.fixed_caps
    P, NF, Q = len(sp), len(fc), len(cm.box_pairs)
    S0 = P + Q
    m = max(int(stride), 1)
    ka = np.arange(0, K, m)
    if ka[-1] != K - 1:
        ka = np.append(ka, K - 1)
    W = len(ka) - 1
    cpx = np.concatenate((np.zeros(P, bool), cm.contact_pairs))  # (P + NF,) off on contact samples
    # the joints' path between neighbouring anchors (total variation) and how far it moves each pair
    step = np.concatenate((np.zeros((1, 6)), np.cumsum(np.abs(np.diff(q, axis=0)), axis=0)))
    dtv = step[ka[1:]] - step[ka[:-1]]  # (W, 6)
    move = np.concatenate((dtv @ cm.rho_pairs.T, (dtv @ cm.rho.T)[:, fc]), axis=1)  # (W, P + NF)
    # a head–mold pair off at every sample of a window is not bounded there, nor measured at an
    # anchor whose windows are both so
    free = np.concatenate(([0], np.cumsum(~contact)))
    all_on = free[ka[1:] + 1] - free[ka[:-1]] == 0  # (W,)
    both = np.concatenate(([True], all_on)) & np.concatenate((all_on, [True])) & contact[ka]
    Pa0, Pa1 = _segments(cm, q[ka])
    # exact at an anchor up to the cutoff plus the larger move of its two windows (beyond, a
    # bound: its windows' tents stay above the cutoff as the exact value's would)
    mf = move[:, P:]
    reach = cutoff + (np.maximum(np.vstack((mf[:1], mf)), np.vstack((mf, mf[-1:]))) if W else np.zeros((1, NF)))
    ds, db, ua, pa, ma = _lower_bounds(cm, Pa0, Pa1, reach, cm.contact_pairs[None, :] & both[:, None], upper=True)
    Va = np.concatenate((ds, db), axis=1)  # (A, P + NF)
    with np.errstate(invalid="ignore"):
        lbw = _tent(Va[:-1], Va[1:], move)
    lbw[:, P:][cm.contact_pairs[None, :] & all_on[:, None]] = np.inf
    limit = cutoff
    if tol is not None:
        limit = min(cutoff, float(np.where(contact[ka][:, None] & cpx, np.inf, Va).min(initial=np.inf))) - tol
    wk = np.minimum(np.arange(K) // m, max(W - 1, 0))  # each sample's window
    V = lbw[wk] if W else np.array(Va)
    V[ka], measured = Va, np.zeros((K, P + NF), bool)
    measured[ka] = True
    U = np.full((K, len(cm.surf_caps)), np.inf)
    U[ka] = ua
    M = np.full((K, len(cm.surf_caps)), np.inf)
    M[ka] = ma
    near = lbw < limit  # (W, P + NF)
    rw = np.flatnonzero(near.any(axis=1))
    if len(rw):
        # the windows' inner samples
        n_in = ka[rw + 1] - ka[rw] - 1
        start = np.repeat(ka[rw] + 1, n_in)
        idx = start + np.arange(int(n_in.sum())) - np.repeat(np.cumsum(n_in) - n_in, n_in)
        w = wk[idx]
        cs = np.flatnonzero(near[rw].any(axis=0))  # the pairs bounded somewhere (columns of ent)
        ent = near[:, cs][w] & ~(contact[idx][:, None] & cpx[cs])  # (n, c) the pairs bounded at each
        keep = ent.any(axis=0)
        cs, ent = cs[keep], ent[:, keep]
        fix = cs >= P
        fu = cs[fix] - P  # the fixed pairs bounded somewhere, and their capsules
        F0, F1 = _segments(cm, q[idx], np.concatenate((sp[cs[~fix]].ravel(), fc[fu])))
        # the fixed bodies: either anchor's distance less how far the capsule moved from / to it
        cu = fc[fu]
        f0, f1, A0, A1, Vu = F0[:, cu], F1[:, cu], Pa0[:, cu], Pa1[:, cu], Va[:, P + fu]
        g0, g1, h0, h1 = A0[w], A1[w], A0[w + 1], A1[w + 1]
        Vf = np.maximum(Vu[w] - _moved(f0, f1, g0, g1), Vu[w + 1] - _moved(f0, f1, h0, h1))
        su = np.flatnonzero(fu >= Q)  # the surface pairs among them
        s = (idx - ka[w]) / (ka[w + 1] - ka[w])  # where between its anchors
        if len(su):
            Vf[:, su] = np.maximum(
                Vf[:, su],
                _surface_between(cm.surf_dims[0][fu[su] - Q], f0[:, su], f1[:, su], g0[:, su], g1[:, su],
                                 h0[:, su], h1[:, su], s, Vu[w][:, su], Vu[w + 1][:, su]),
            )  # fmt: skip
        cur = V[idx[:, None], P + fu[None, :]]
        V[idx[:, None], P + fu[None, :]] = np.where(ent[:, fix], np.maximum(cur, Vf), cur)
        sm = cs >= S0
        if sm.any():  # still below: the chord bound of each axis point on its own
            sc = cs[sm] - S0
            ks, jj = _nonzero2(ent[:, sm] & (V[idx[:, None], S0 + sc[None, :]] < limit))
            if len(ks):
                js, wk_ = sc[jj], w[ks]
                V[idx[ks], S0 + js] = np.maximum(
                    V[idx[ks], S0 + js],
                    _axis_between(cm, js, F0[ks], F1[ks], Pa0[wk_], Pa1[wk_], Pa0[wk_ + 1], Pa1[wk_ + 1],
                                  s[ks], pa[wk_, js], pa[wk_ + 1, js]),
                )  # fmt: skip
        # the self pairs (exact, cheaper than bounding them), and the rest still below the limit
        todo = ent & (~fix | (V[idx[:, None], cs[None, :]] < limit))
        ks, jc = _nonzero2(todo)
        _measure(cm, F0, F1, ks, idx[ks], cs[jc], V, U, M, measured, cutoff)
    cr, cc = np.flatnonzero(contact), np.flatnonzero(cpx)
    if len(cr) and len(cc):  # the pairs not checked there
        V[np.ix_(cr, cc)] = np.inf
    return V, measured, U, M


def _measure(cm: CollisionModel, F0, F1, rows, ks, js, V, U, M, measured, cutoff: float) -> None:
    """Measure pairs ``js`` at samples ``ks`` (their segments rows ``rows`` of F0, F1 (n, C, 3))
    into V, U, M and ``measured`` of :func:`_distances`: self pairs and boxes exact, the surface
    as :func:`_surface_capsule` (to ``cutoff``)."""
    if not len(ks):
        return
    P, Q = len(cm.self_pairs), len(cm.box_pairs)
    r = cm.radii
    vals = np.empty(len(ks))
    sf = js < P
    if sf.any():
        a, b = cm.self_pairs[js[sf], 0], cm.self_pairs[js[sf], 1]
        ro = rows[sf]
        vals[sf] = _seg_seg(F0[ro, a], F1[ro, a], F0[ro, b], F1[ro, b]) - (r[a] + r[b])
    bx = (js >= P) & (js < P + Q)
    if bx.any():
        c, bi = cm.box_pairs[js[bx] - P, 0], cm.box_pairs[js[bx] - P, 1]
        ro = rows[bx]
        vals[bx] = _seg_box(F0[ro, c], F1[ro, c], cm.box_c[bi], cm.box_R[bi], cm.box_h[bi]) - r[c]
    sf = js >= P + Q
    if sf.any():
        n, ro = js[sf] - P - Q, rows[sf]
        c = cm.surf_caps[n]
        vals[sf], U[ks[sf], n], _, M[ks[sf], n] = _surface_capsule(cm, n, F0[ro, c], F1[ro, c], cutoff, points=True)
    V[ks, js] = np.maximum(V[ks, js], vals)
    measured[ks, js] = True


def closest(
    cm: CollisionModel,
    q: np.ndarray,
    contact: np.ndarray | None = None,
    cutoff: float = REPORT_RANGE,
    stride: int = CLOSEST_STRIDE,
    tol: float = CLOSEST_TOL,
) -> tuple[float, int, int]:
    """The smallest signed distance between any checked pair over every sample of q (K, 6), m
    (negative: penetration), the pair (index for :meth:`CollisionModel.pair_of`) and the sample:
    the distance measured at that sample (exact; the surface's to :data:`SURFACE_TOL`, or to
    the grid mesh's ``slack`` where it bends too much for that), and no sample is closer than
    it less ``tol`` (m) where it is below ``cutoff`` (beyond, a bound). ``contact`` as for
    :func:`check_samples`. Branch and bound over the samples (:func:`_distances`): a sample is
    measured only where it could be closer than the closest one measured less ``tol``."""
    q = np.atleast_2d(np.asarray(q, float))
    V, measured, U, M = _distances(cm, q, contact, cutoff, stride, tol)
    return _closest_of(cm, q, V, measured, U, M, cutoff, tol)


def _closest_of(
    cm: CollisionModel,
    q: np.ndarray,
    V: np.ndarray,
    measured: np.ndarray,
    U: np.ndarray,
    M: np.ndarray,
    cutoff: float,
    tol: float,
) -> tuple[float, int, int]:
    """:func:`closest` from its :func:`_distances` (V, measured, U, M) of q (K, 6): the smallest
    measured distance d — where a surface pair's bounds there disagree by more than
    :data:`SURFACE_TOL` and twice the grid mesh's slack, coal's distance there first (at most
    :data:`CLOSEST_STEPS` times) — once no bound not measured is below d − ``tol`` (those are
    measured, and it starts again); failing that, the smallest lower bound. V, measured, U and
    M are updated in place (the caller's, made for this call)."""
    S0 = len(cm.self_pairs) + len(cm.box_pairs)
    slack = 0.0 if cm.surface is None else 2.0 * cm.surface.slack
    coal_n = 0
    for _ in range(4 * CLOSEST_STEPS):
        mr = np.flatnonzero(np.logical_or.reduce(measured, axis=1))  # the samples with a measured pair (in order;
        # ndarray.any(axis=1) is the same reduction at twice the cost: ~50 against ~28 µs on 1242 × 40)
        if not len(mr):
            return np.inf, 0, 0
        Vm = np.where(measured[mr], V[mr], np.inf)
        i, j = (int(x) for x in np.unravel_index(int(np.argmin(Vm)), Vm.shape))
        k, d = int(mr[i]), float(Vm[i, j])
        if j >= S0 and d < cutoff and U[k, j - S0] - d > max(SURFACE_TOL, slack):
            if coal_n >= CLOSEST_STEPS:
                break
            coal_n += 1  # a surface minimum whose bounds disagree: coal's distance there
            if M[k, j - S0] - cm.surface.slack > d:  # (else coal's could not raise it: _surface_exact)
                P0, P1 = _segments(cm, q[k : k + 1])
                V[k, j] = max(d, _surface_exact(cm, j - S0, P0[0], P1[0], bounds=(d, float(U[k, j - S0]))))
            U[k, j - S0] = V[k, j]
            continue
        if d >= cutoff:
            return d, j, k
        ks, js = _nonzero2(V < d - tol)  # (none measured: every measured value is d or more)
        if not len(ks):
            return d, j, k
        rows = np.unique(ks)  # closer bounds left unmeasured: measured, all at once
        F0, F1 = _segments(cm, q[rows])
        _measure(cm, F0, F1, np.searchsorted(rows, ks), ks, js, V, U, M, measured, cutoff)
    k, j = (int(x) for x in np.unravel_index(int(np.argmin(V)), V.shape))  # the smallest lower bound
    return float(V[k, j]), j, k


#: At most this many coal queries of :func:`closest` (a surface minimum whose bounds disagree).
CLOSEST_STEPS = 4


def sample_distances(
    cm: CollisionModel,
    q: np.ndarray,
    contact: np.ndarray | None = None,
    cutoff: float = REPORT_RANGE,
    stride: int = CLOSEST_STRIDE,
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest signed distance between any checked pair at every sample of q (K, 6), m
    (negative: penetration depth of the deepest point), and which pair (K,) (index for
    :meth:`CollisionModel.pair_of`). Exact (NumPy; the surface's to :data:`SURFACE_TOL`) where
    it is below ``cutoff``; elsewhere a lower bound above it. ``contact`` as for
    :func:`check_samples`. No coal, no early exit; every ``stride``-th sample is measured and
    the others only where they could come below ``cutoff`` (:func:`_distances`). For the
    smallest distance alone, :func:`closest` is cheaper."""
    V = _distances(cm, q, contact, cutoff, stride, None)[0]
    j = np.argmin(V, axis=1)
    return V[np.arange(len(V)), j], j


def box_top(box: Box, T: np.ndarray) -> float:
    """Highest point of a fixed box along the z axis of frame T (4, 4) (base frame), m, in T."""
    corners = box.c + (np.array(np.meshgrid(*[(-1.0, 1.0)] * 3)).reshape(3, -1).T * box.h) @ box.R.T
    return float(((corners - T[:3, 3]) @ T[:3, 2]).max())


def _capsule_transform(p0: np.ndarray, p1: np.ndarray):
    import coal

    d = p1 - p0
    z = d / np.linalg.norm(d)
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    return coal.Transform3s(np.column_stack((x, np.cross(z, x), z)), 0.5 * (p0 + p1))


def _exact(cm: CollisionModel, shapes, P0: np.ndarray, P1: np.ndarray, kind: str, p: int, req, res) -> float:
    """coal's signed distance (m) of pair ``p`` with the capsules at world segments P0, P1 (C, 3)."""
    import coal

    if kind == "self":
        a, b = cm.self_pairs[p]
        Tb = _capsule_transform(P0[b], P1[b])
        gb = shapes[b]
    elif p >= len(cm.box_pairs):  # the mold surface: its bounds; coal where they are inconclusive
        return _surface_exact(cm, p - len(cm.box_pairs), P0, P1, req, res)
    else:
        a, bi = cm.box_pairs[p]
        box = cm.boxes[bi]
        Tb = coal.Transform3s(box.R, box.c)
        gb = shapes[len(cm.capsules) + bi]
    res.clear()
    return float(coal.distance(shapes[a], _capsule_transform(P0[a], P1[a]), gb, Tb, req, res))


def capsule_segments(cm: CollisionModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment ends p0, p1 of every capsule (arm, then head) in the robot base frame (m) at
    joint values q: (K, C, 3) each for q (K, 6), (C, 3) for q (6,) (rad). The capsules are the
    points within ``cm.capsules[c].radius`` of these segments."""
    q = np.asarray(q, float)
    P0, P1 = _segments(cm, np.atleast_2d(q))
    return (P0[0], P1[0]) if q.ndim == 1 else (P0, P1)


def closest_points(cm: CollisionModel, q: np.ndarray, pair: tuple[str, str]) -> tuple[np.ndarray, np.ndarray, float]:
    """The two closest points (robot base frame, m) of the bodies named ``pair`` (a moving
    capsule, then a capsule, a fixed box or :data:`SURFACE`, as :meth:`CollisionModel.pair_of`
    names them) at joint values q (6,) (rad), and coal's signed distance between them (m;
    negative: penetration, the points then its witnesses). Raises KeyError for an unknown name."""
    import coal

    caps = {c.name: i for i, c in enumerate(cm.capsules)}
    P0, P1 = capsule_segments(cm, np.asarray(q, float).reshape(6))
    a = caps[pair[0]]
    ca = cm.capsules[a]
    ga = coal.Capsule(ca.radius, float(np.linalg.norm(ca.p1 - ca.p0)))
    boxes = {b.name: b for b in cm.boxes}
    if pair[1] in caps:
        cb = cm.capsules[caps[pair[1]]]
        gb = coal.Capsule(cb.radius, float(np.linalg.norm(cb.p1 - cb.p0)))
        Tb = _capsule_transform(P0[caps[pair[1]]], P1[caps[pair[1]]])
    elif pair[1] in boxes:
        box = boxes[pair[1]]
        gb, Tb = coal.Box(*(2.0 * box.h)), coal.Transform3s(box.R, box.c)
    elif pair[1] == SURFACE and cm.surface is not None:
        gb, Tb = cm.surface.mesh(), coal.Transform3s()
    else:
        raise KeyError(f"no body {pair[1]!r} in the collision model")
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    req.enable_signed_distance = True
    d = coal.distance(ga, _capsule_transform(P0[a], P1[a]), gb, Tb, req, res)
    return np.array(res.getNearestPoint1(), float), np.array(res.getNearestPoint2(), float), float(d)
