"""Collision model of the cell: the whole arm, the AFP head, the table, the mold box and obstacles.

Model and data are kept apart as in pinocchio: a :class:`CollisionModel` is constant (built once
per cell and mold box by :func:`build_collision_model`) and holds a ``pinocchio.GeometryModel``
of coal primitives plus the same bodies as arrays; :func:`check_samples` is a pure function of it
and the joint values (K, 6), allocating its own scratch data per call.

Bodies (frames as in the URDF; lengths m):

* the arm: one capsule per link of the KR 210 R2700 extra, sized to envelope the published
  outline (link lengths 350/1150/1200/215 mm, A3 offset 41 mm); ``base_link`` is fixed;
* the AFP head: a capsule on ``tool0`` (``[collision] head``/``head_radius``), the housing only —
  it ends ``head`` above the TCP so the roller, which presses the tow onto the laminate by
  design, is not a collision body;
* the table (box below its plane; under a curved mold :data:`CURVED_TABLE_DROP` lower), the mold box (:class:`~layla_planner.placement.MoldBox`) and
  the cell file's ``[[obstacle]]`` boxes — fixed boxes.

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
surface is the planner's check).

Speed: forward kinematics of all samples is one vectorised pass; distances are screened in NumPy
with Lipschitz lower bounds (capsule against box through points spaced along the segment;
capsule against capsule exactly), first on every ``stride``-th sample with a bound on how far any
body point moves until the next (conservative advancement: Σ_j ρ_j |Δq_j|), then sample by
sample only in windows that could be close. coal computes the exact signed distance
(penetration) of every candidate below the margin and of the reported closest pair.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from .kinematics import joint_frames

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
    "contact_mask",
    "cell_collision_model",
    "ARM_CAPSULES",
]

#: Arm capsules of the KR 210 R2700 extra: (name, joint index (0 = base), p0, p1 in that joint's
#: frame, radius). Envelopes of the published outline, not the exact castings. The URDF's frames: A2 at x = 0.35 of link_1, A3 at x = 1.15 of link_2, A4 at
#: z = −0.041 of link_3, A5 at x = 1.2 of link_4, flange at x = 0.215 of link_5.
ARM_CAPSULES: tuple[tuple[str, int, tuple[float, float, float], tuple[float, float, float], float], ...] = (
    ("base_link", 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.25), 0.30),  # foot, ~0.6 m across
    ("link_1", 1, (0.0, 0.0, -0.20), (0.35, 0.0, 0.0), 0.25),  # carousel up to A2
    # the link arm (rocker) A2–A3 runs beside the arm, 0.29 m along the A2 axis from the arm's
    # plane: so A3 folds to +155° without rocker and forearm meeting (they cannot, as modelled)
    ("link_2", 2, (0.0, -0.29, 0.0), (1.15, -0.29, 0.0), 0.16),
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
#: Body name of the mold surface.
SURFACE = "mold surface"
#: Grid step (m) the mold surface is sampled at as a body, and the spacing of the points along a
#: capsule's axis compared with it.
SURFACE_STEP = 0.005
SURFACE_POINT_SPACING = 0.02
#: Radii (m) of the slope maps of a surface body (the slope bound near a point; see SurfaceBody).
SURFACE_SLOPE_RADII = (0.02, 0.05, 0.1, 0.2, 0.4)


@dataclass(frozen=True, eq=False)
class SurfaceBody:
    """The mold surface as a collision body: the solid below a height field z = f(x, y)
    (laminate frame) over its footprint ``lo``–``hi`` (xy, m), sampled on a grid of
    :data:`SURFACE_STEP` (bilinear in between).

    Distances are lower bounds: a point p with vertical gap g = z − f(x, y) is at least
    min(r, g / √(1 + s_r²)) from the surface for every radius r, s_r the largest slope |∇f|
    within r of xy (by Cauchy–Schwarz z − f(x′, y′) ≥ g − s_r·|xy − x′y′| there; points further
    off in xy are further than r anyway), g less the interpolation error ``slack``; the slopes
    come from maps dilated by :data:`SURFACE_SLOPE_RADII` (less 1.5 grid steps) and the whole
    footprint's (a steep mold part far off does not weaken the bound near a flat one); outside the
    footprint, with g taken at the nearest footprint point and its xy distance o to it, at least
    √(o² + max(g, 0)²/(1 + s²)). A capsule is checked at points
    :data:`SURFACE_POINT_SPACING` apart along its axis (half that spacing less again).

    Attributes:
        T: (4, 4) laminate frame in the robot base frame.
        lo, hi: (2,) footprint, m (laminate xy).
        z: (nx, ny) heights at the grid nodes lo + step·(i, j), m.
        step: grid step, m.
        radii: (L,) dilation radii of ``k`` (m; the last: the whole footprint).
        k: (L, nx, ny) 1 / √(1 + s²), s the largest slope within radii[l] of node (i, j).
        slack: (nx, ny) bound of |f − bilinear| in the cells round each node (m).
        top: highest point of the surface over the footprint, m.
    """

    T: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    z: np.ndarray
    step: float
    radii: np.ndarray
    k: np.ndarray
    slack: np.ndarray
    top: float

    def mesh(self):
        """The grid as a coal triangle mesh (BVH), base frame, built on first use: the exact
        distance of a capsule the bounds put near (``check_samples``)."""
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

    def point_distance(self, p_lam: np.ndarray) -> np.ndarray:
        """Lower bound (n,) of the signed distance (m; −: below the surface, inside the mold) of
        points p_lam (n, 3) (laminate frame)."""
        xy = p_lam[:, :2]
        c = np.clip(xy, self.lo, self.hi)
        out_xy = np.linalg.norm(xy - c, axis=1)
        u = (c - self.lo) / self.step
        i = np.minimum(u.astype(int), np.array(self.z.shape) - 2)
        f = u - i
        z = self.z
        h = (
            z[i[:, 0], i[:, 1]] * (1 - f[:, 0]) * (1 - f[:, 1])
            + z[i[:, 0] + 1, i[:, 1]] * f[:, 0] * (1 - f[:, 1])
            + z[i[:, 0], i[:, 1] + 1] * (1 - f[:, 0]) * f[:, 1]
            + z[i[:, 0] + 1, i[:, 1] + 1] * f[:, 0] * f[:, 1]
        )
        g = p_lam[:, 2] - h - self.slack[i[:, 0], i[:, 1]]
        # within r of xy the slope is below s_r: d ≥ g k_r there, and ≥ r beyond; every r bounds
        k = self.k[:, i[:, 0], i[:, 1]]  # (L, n)
        r = (self.radii - 1.5 * self.step)[:, None]
        d = np.where(g > 0.0, np.max(np.minimum(r, g * k), axis=0), g * k[0])
        # outside: |xy − xy′|² ≥ out² + |c − xy′|² (c the projection), so d² ≥ out² + max(d, 0)²
        return np.where(out_xy > 0.0, np.hypot(out_xy, np.maximum(d, 0.0)), d)


def surface_body(surface, T: np.ndarray, lo, hi, step: float = SURFACE_STEP) -> SurfaceBody:
    """The :class:`SurfaceBody` of a height field ``surface`` (anything with ``evaluate(xy,
    order)`` as :class:`layla_planner.surface.HeightField`, laminate frame) over the footprint
    lo–hi (xy, m), the laminate frame at T (4, 4) in the base frame."""
    lo, hi = np.asarray(lo, float)[:2], np.asarray(hi, float)[:2]
    nx, ny = (np.maximum(np.ceil((hi - lo) / step), 1).astype(int) + 1).tolist()
    gx = lo[0] + step * np.arange(nx)
    gy = lo[1] + step * np.arange(ny)
    xy = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    from scipy.ndimage import maximum_filter

    f, fx, fy, fxx, fxy, fyy = surface.evaluate(xy, 2)
    # |f″| near each node (the cells round it): bilinear error ≤ step²/8 · (|fxx| + |fyy|) +
    # step²/4 · |fxy|, doubled for the nodes' own sampling of the maxima; the slope between
    # nodes grows by at most step · |f″|
    curv = maximum_filter((np.abs(fxx) + np.abs(fyy) + 2 * np.abs(fxy)).reshape(nx, ny), size=5, mode="nearest")
    slack = 0.25 * step * step * curv
    slope = np.hypot(fx, fy).reshape(nx, ny) + step * curv
    radii = np.array([*SURFACE_SLOPE_RADII, np.inf])
    smax = [maximum_filter(slope, size=2 * int(np.ceil(r / step)) + 1, mode="nearest") for r in SURFACE_SLOPE_RADII]
    smax.append(np.full_like(slope, slope.max()))
    z = f.reshape(nx, ny)
    return SurfaceBody(
        np.asarray(T, float),
        lo,
        lo + step * (np.array([nx, ny]) - 1),
        z,
        float(step),
        radii,
        1.0 / np.hypot(1.0, np.array(smax)),
        slack,
        float(z.max() + slack.max()),
    )


def _surface_bounds(cm: CollisionModel, P0: np.ndarray, P1: np.ndarray, cutoff: float = np.inf) -> np.ndarray:
    """Lower bounds (K, S) of the distances of the capsules ``cm.surf_caps`` at segments P0, P1
    (K, C, 3) to the mold surface; where the capsule's lowest point is more than ``cutoff``
    above the surface's top, that height (a bound too)."""
    sb = cm.surface
    K = len(P0)
    out = np.empty((K, len(cm.surf_caps)))
    if sb is None:
        return out
    R, t = sb.T[:3, :3], sb.T[:3, 3]
    for n, c in enumerate(cm.surf_caps):
        r = cm.capsules[c].radius
        A = (P0[:, c] - t) @ R
        B = (P1[:, c] - t) @ R
        low = np.minimum(A[:, 2], B[:, 2]) - r - sb.top
        out[:, n] = low
        near = np.flatnonzero(low < cutoff)
        if not len(near):
            continue
        L = float(np.linalg.norm(cm.capsules[c].p1 - cm.capsules[c].p0))
        m = int(np.ceil(L / SURFACE_POINT_SPACING)) + 1
        u = np.linspace(0.0, 1.0, m)
        An, Bn = A[near], B[near]
        # above the top a point is at least that far: only the points lower than the cutoff are
        # looked up on the surface
        d = An[:, 2:3] + u[None, :] * (Bn[:, 2:3] - An[:, 2:3]) - sb.top  # (n, m)
        i, j = np.nonzero(d - r < cutoff)
        if len(i):
            d[i, j] = sb.point_distance(An[i] + u[j, None] * (Bn[i] - An[i]))
        d = d.min(axis=1)
        out[near, n] = np.maximum(low[near], d - 0.5 * L / (m - 1)) - r
    return out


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
        capsules: moving bodies, arm then head.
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

    @property
    def fixed_caps(self) -> np.ndarray:
        """(Q + S,) the capsule of each body–fixed pair (boxes, then the surface)."""
        return np.concatenate((self.box_pairs[:, 0], self.surf_caps)).astype(int)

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

    @property
    def box_c(self) -> np.ndarray:
        return np.array([b.c for b in self.boxes]).reshape(-1, 3)

    @property
    def box_R(self) -> np.ndarray:
        return np.array([b.R for b in self.boxes]).reshape(-1, 3, 3)

    @property
    def box_h(self) -> np.ndarray:
        return np.array([b.h for b in self.boxes]).reshape(-1, 3)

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
        d = self.distance
        depth = f"penetration {-d * 1e3:.1f} mm" if d < 0 else f"{d * 1e3:.1f} mm apart, under the margin"
        return f"{self.pair[0]} collides with {self.pair[1]} at {where}: {depth}"


# --------------------------------------------------------------------------------------------
# building
# --------------------------------------------------------------------------------------------
def _box_from_bounds(name: str, lo, hi, T: np.ndarray) -> Box:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"{name}: box needs xmin ymin zmin xmax ymax zmax with max > min, got {lo}, {hi}")
    c = T[:3, :3] @ (0.5 * (lo + hi)) + T[:3, 3]
    return Box(name, c, T[:3, :3].copy(), 0.5 * (hi - lo))


def build_collision_model(
    robot: RobotModel,
    head: tuple[np.ndarray, np.ndarray, float],
    boxes: list[Box],
    margin: float = 0.0,
    contact_boxes: tuple[str, ...] = ("mold", "table"),
    skip: tuple[tuple[str, str], ...] = (),
    surface: SurfaceBody | None = None,
) -> CollisionModel:
    """The collision model of the arm (:data:`ARM_CAPSULES`), a head capsule ``(p0, p1, radius)``
    in ``tool0`` and fixed ``boxes`` (base frame). Pairs of the head with ``contact_boxes`` are
    skipped on contact samples; ``skip`` (body, box) pairs are not checked at all. ``surface``:
    the mold surface as a body, checked against every moving capsule at every sample (no
    contact skip: the head housing ends above the roller)."""
    caps, self_pairs, rho = _moving_bodies(robot, head)
    C = len(caps)
    box_pairs = np.array(
        [(a, b) for a in range(C) for b in range(len(boxes)) if (caps[a].name, boxes[b].name) not in skip], dtype=int
    ).reshape(-1, 2)
    contact = np.array([caps[a].name == HEAD and boxes[b].name in contact_boxes for a, b in box_pairs], bool)
    surf_caps = np.array([c for c in range(C) if caps[c].joint > 0 and surface is not None], int)
    contact = np.concatenate((contact, np.zeros(len(surf_caps), bool)))
    return CollisionModel(
        robot, caps, tuple(boxes), self_pairs, box_pairs, contact, float(margin), rho, surface, surf_caps
    )


def _moving_bodies(robot: RobotModel, head) -> tuple[tuple[Capsule, ...], np.ndarray, np.ndarray]:
    """The capsules (arm, then head), the self pairs checked and ρ of a robot and head: the part
    of a model that does not depend on the boxes, made once per robot and head (the planner
    builds a model per course, for its own mold box). Arrays read-only."""
    hp0, hp1, hr = head
    key = (tuple(np.asarray(hp0, float).tolist()), tuple(np.asarray(hp1, float).tolist()), float(hr))
    per_robot = _MOVING.setdefault(robot, {})
    if key in per_robot:
        return per_robot[key]
    caps = [Capsule(n, j, np.asarray(a, float), np.asarray(b, float), float(r)) for n, j, a, b, r in ARM_CAPSULES]
    f2t = robot.flange_to_tool0
    caps.append(
        Capsule(
            HEAD,
            6,
            f2t[:3, :3] @ np.asarray(hp0, float) + f2t[:3, 3],
            f2t[:3, :3] @ np.asarray(hp1, float) + f2t[:3, 3],
            float(hr),
        )
    )
    C = len(caps)
    # adjacent bodies touch at their joint by construction: the pairs filtered once, here
    self_pairs = np.array(
        [(a, b) for a in range(C) for b in range(a + 1, C) if abs(caps[a].joint - caps[b].joint) > 1], dtype=int
    ).reshape(-1, 2)
    # ρ: chain bound of every capsule point's distance from each upstream joint origin
    step = np.linalg.norm(robot.joint_origins[:, :3, 3], axis=1)  # |origin of joint i in joint i−1|
    rho = np.zeros((C, 6))
    for c, cap in enumerate(caps):
        reach = max(np.linalg.norm(cap.p0), np.linalg.norm(cap.p1)) + cap.radius
        for j in range(1, cap.joint + 1):
            rho[c, j - 1] = reach + float(np.sum(step[j : cap.joint]))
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
        boxes.append(_box_from_bounds(f"obstacle '{ob.name}'", ob.box[:3], ob.box[3:], T))
    z_top = float(cell.tcp.xyz[2]) - col.head_clearance - col.head_radius
    head = (
        np.array([0.0, 0.0, col.head_start]),
        np.array([0.0, 0.0, max(z_top, col.head_start + 1e-3)]),
        col.head_radius,
    )
    # a curved mold's box is a bounding box: the head rides inside it wherever the surface is
    # low, so only a flat mold's (a slab: the mold itself) is checked against the head
    return build_collision_model(robot, head, boxes, col.margin, skip=() if flat else ((HEAD, "mold"),), surface=sb)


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


def _segments(cm: CollisionModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World segment ends (K, C, 3) of every capsule at joint values q (K, 6)."""
    F = joint_frames(cm.robot, q)  # (K, 6, 4, 4)
    K = len(q)
    C = len(cm.capsules)
    P0 = np.empty((K, C, 3))
    P1 = np.empty((K, C, 3))
    for c, cap in enumerate(cm.capsules):
        if cap.joint == 0:
            P0[:, c], P1[:, c] = cap.p0, cap.p1
        else:
            T = F[:, cap.joint - 1]
            P0[:, c] = T[:, :3, :3] @ cap.p0 + T[:, :3, 3]
            P1[:, c] = T[:, :3, :3] @ cap.p1 + T[:, :3, 3]
    return P0, P1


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
    cm: CollisionModel, P0: np.ndarray, P1: np.ndarray, cutoff: float = np.inf, skip: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Distances (K, P) of the self pairs and lower bounds (K, Q) of the capsule–box signed
    distances (−: penetration) at the samples of P0, P1 (K, C, 3): exact where a bound (the
    segment midpoint's signed distance less half the segment and the radius) is below
    ``cutoff`` (m), that bound elsewhere; ``inf`` where ``skip`` (K, Q + S) is set (pairs the caller
    does not check at that sample: not measured at all)."""
    r = np.array([c.radius for c in cm.capsules])
    sp = cm.self_pairs
    d_self = _seg_seg(P0[:, sp[:, 0]], P1[:, sp[:, 0]], P0[:, sp[:, 1]], P1[:, sp[:, 1]]) - (r[sp[:, 0]] + r[sp[:, 1]])
    caps, bi = cm.box_pairs[:, 0], cm.box_pairs[:, 1]
    c, R, h = cm.box_c[bi], cm.box_R[bi], cm.box_h[bi]
    A, B = P0[:, caps], P1[:, caps]  # (K, Q, 3)
    half = 0.5 * np.linalg.norm(B - A, axis=-1)
    # the signed distance to a box is 1-Lipschitz: the segment's midpoint's, less its half length
    d = 0.5 * (A + B) - c
    l0, l1, l2 = (
        np.abs(d[..., 0] * R[:, 0, i] + d[..., 1] * R[:, 1, i] + d[..., 2] * R[:, 2, i]) - h[:, i] for i in range(3)
    )
    o0, o1, o2 = np.maximum(l0, 0.0), np.maximum(l1, 0.0), np.maximum(l2, 0.0)
    d_mid = np.sqrt(o0 * o0 + o1 * o1 + o2 * o2) + np.minimum(np.maximum(np.maximum(l0, l1), l2), 0.0)
    d_box = d_mid - half - r[caps]
    if skip is not None:  # (K, Q + S): the surface pairs are never skipped
        d_box[np.asarray(skip)[..., : d_box.shape[1]]] = np.inf
    near = np.nonzero(d_box < cutoff)
    if len(near[0]):
        q = near[1]
        d_box[near] = _seg_box(A[near], B[near], c[q], R[q], h[q]) - r[caps][q]
    if cm.surface is not None:
        d_box = np.concatenate((d_box, _surface_bounds(cm, P0, P1, cutoff)), axis=1)
    return d_self, d_box


# --------------------------------------------------------------------------------------------
# the check
# --------------------------------------------------------------------------------------------
def _coarse(cm: CollisionModel, q, contact, stride: int, cutoff: float):
    """The coarse pass over windows of ``stride`` samples: (q (K, 6), contact (K,), K, stride m,
    windows W, first samples k0 (W,), move (W, C) bound of any body point's displacement within
    each window, and the pair distances ds, db at k0 as :func:`_lower_bounds`, exact up to
    ``cutoff`` plus the largest move; ``inf`` for a head–mold pair in a window with every sample
    on the mold, where it is not checked)."""
    q = np.atleast_2d(np.asarray(q, float))
    K = len(q)
    contact = np.zeros(K, bool) if contact is None else np.asarray(contact, bool)
    m = max(int(stride), 1)
    W = -(-K // m)
    k0 = np.arange(W) * m
    pad = np.concatenate((q, np.repeat(q[-1:], W * m - K, axis=0)))
    move = np.abs(pad.reshape(W, m, 6) - q[k0][:, None, :]).max(axis=1) @ cm.rho.T  # (W, C)
    on_mold = (
        cm.contact_pairs[None, :] & contact[np.minimum(np.arange(W * m), K - 1)].reshape(W, m).all(axis=1)[:, None]
    )
    ds, db = _lower_bounds(cm, *_segments(cm, q[k0]), cutoff + float(move.max(initial=0.0)), on_mold)
    return q, contact, K, m, W, k0, move, ds, db


def check_samples(
    cm: CollisionModel, q: np.ndarray, contact: np.ndarray | None = None, stride: int = 16
) -> CollisionReport:
    """Check every sample of a motion q (K, 6) (rad) against the collision model.

    Args:
        cm: the collision model.
        q: joint values, one row per 4 ms sample.
        contact: (K,) bool, samples where the roller is on the mold (:func:`contact_mask`): the
            head–mold pair is not checked there. None: no contact (a transfer, a stop).
        stride: samples per window of the coarse pass.

    Returns:
        The first sample (in time) where a pair is closer than ``cm.margin``, with the pair and
        its signed distance from coal; else ``ok`` with the closest pair seen.
    """
    import coal

    q, contact, K, m, W, k0, move, ds, db = _coarse(cm, q, contact, stride, cm.margin + REPORT_RANGE)
    thr = cm.margin
    sp, bc = cm.self_pairs, cm.fixed_caps
    near_self = ds - move[:, sp[:, 0]] - move[:, sp[:, 1]] < thr
    near_box = np.asarray(db - move[:, bc] < thr)
    windows = np.flatnonzero(near_self.any(axis=1) | near_box.any(axis=1))
    # closest pair of the coarse pass (for the report when nothing is near)
    db_off = np.where(cm.contact_pairs[None, :] & contact[k0][:, None], np.inf, db)
    best = _closest(ds, db_off, k0)
    exact_n = 0
    if len(windows):
        idx = (windows[:, None] * m + np.arange(m)[None, :]).ravel()
        idx = idx[idx < K]
        F0, F1 = _segments(cm, q[idx])
        fs, fb = _lower_bounds(cm, F0, F1, cm.margin + REPORT_RANGE, cm.contact_pairs[None, :] & contact[idx][:, None])
        best = min(best, _closest(fs, fb, idx))
        cand_s = np.argwhere(fs < thr)
        cand_b = np.argwhere(fb < thr)
        if len(cand_s) or len(cand_b):
            req, res = coal.DistanceRequest(), coal.DistanceResult()
            shapes = [cm.geometry.geometryObjects[i].geometry for i in range(cm.geometry.ngeoms)]
            cand = sorted(
                [(int(idx[i]), "self", int(p)) for i, p in cand_s] + [(int(idx[i]), "box", int(p)) for i, p in cand_b]
            )
            hit: tuple[float, str, int] | None = None
            for n, (i, kind, p) in enumerate(cand):  # in time order: the first colliding sample ends it
                if hit is not None and i != cand[n - 1][0]:
                    break
                d = _exact(cm, shapes, F0[np.searchsorted(idx, i)], F1[np.searchsorted(idx, i)], kind, p, req, res)
                exact_n += 1
                if d < thr and (hit is None or d < hit[0]):  # the deepest pair of that sample
                    hit, at = (d, kind, p), i
            if hit is not None:
                return CollisionReport(False, at, cm.pair_names(hit[1], hit[2]), hit[0], at, exact_n)
    return CollisionReport(True, None, cm.pair_names(best[2], best[3]), best[0], best[1], exact_n)


def sample_distances(
    cm: CollisionModel,
    q: np.ndarray,
    contact: np.ndarray | None = None,
    cutoff: float = REPORT_RANGE,
    stride: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest signed distance between any checked pair at every sample of q (K, 6), m
    (negative: penetration depth of the deepest point), and which pair (K,) (index for
    :meth:`CollisionModel.pair_of`). Exact (NumPy) where it is below ``cutoff``; elsewhere a
    lower bound above it. ``contact`` as for :func:`check_samples`. For planning (a transfer's
    clearance at every tick): no coal, no early exit. Windows of ``stride`` samples that stay
    beyond ``cutoff`` by the bound on how far the bodies move within them (as in
    :func:`check_samples`) are not measured sample by sample."""
    q, contact, K, m, W, k0, move, ds, db = _coarse(cm, q, contact, stride, cutoff)
    sp = cm.self_pairs
    lb = np.concatenate((ds - move[:, sp[:, 0]] - move[:, sp[:, 1]], db - move[:, cm.fixed_caps]), axis=1)
    # a head–mold pair counts in a window with a sample off the mold
    cw = np.asarray(contact[np.minimum(np.arange(W * m), K - 1)].reshape(W, m).all(axis=1), bool)
    lb[:, len(sp) :] = np.where(cm.contact_pairs[None, :] & cw[:, None], np.inf, lb[:, len(sp) :])
    jw = np.argmin(lb, axis=1)
    d = np.repeat(lb[np.arange(W), jw], m)[:K]
    j = np.repeat(jw, m)[:K]
    near = np.flatnonzero(lb[np.arange(W), jw] < cutoff)
    if len(near):
        idx = (near[:, None] * m + np.arange(m)[None, :]).ravel()
        idx = idx[idx < K]
        fs, fb = _lower_bounds(cm, *_segments(cm, q[idx]), cutoff, cm.contact_pairs[None, :] & contact[idx][:, None])
        f = np.concatenate((fs, fb), axis=1)
        jf = np.argmin(f, axis=1)
        d[idx], j[idx] = f[np.arange(len(idx)), jf], jf
    return d, j


def box_top(box: Box, T: np.ndarray) -> float:
    """Highest point of a fixed box along the z axis of frame T (4, 4) (base frame), m, in T."""
    corners = box.c + (np.array(np.meshgrid(*[(-1.0, 1.0)] * 3)).reshape(3, -1).T * box.h) @ box.R.T
    return float(((corners - T[:3, 3]) @ T[:3, 2]).max())


def _closest(ds: np.ndarray, db: np.ndarray, idx: np.ndarray) -> tuple[float, int, str, int]:
    """(distance, sample, kind, pair) of the smallest lower bound."""
    out = (np.inf, int(idx[0]), "self", 0)
    if ds.size:
        i, p = np.unravel_index(int(np.argmin(ds)), ds.shape)
        out = min(out, (float(ds[i, p]), int(idx[i]), "self", int(p)))
    if db.size:
        i, p = np.unravel_index(int(np.argmin(db)), db.shape)
        out = min(out, (float(db[i, p]), int(idx[i]), "box", int(p)))
    return out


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
    elif p >= len(cm.box_pairs):  # the mold surface: coal against its grid mesh, unless inside
        sb = cm.surface
        n = p - len(cm.box_pairs)
        c = int(cm.surf_caps[n])
        A, B = (P0[c] - sb.T[:3, 3]) @ sb.T[:3, :3], (P1[c] - sb.T[:3, 3]) @ sb.T[:3, :3]
        pts = A + np.linspace(0.0, 1.0, 33)[:, None] * (B - A)
        if (sb.point_distance(pts) < 0.0).any():  # the axis below the surface: in the mold
            return float(_surface_bounds(cm, P0[None], P1[None])[0, n])
        res.clear()
        d = coal.distance(shapes[c], _capsule_transform(P0[c], P1[c]), sb.mesh(), coal.Transform3s(), req, res)
        return float(d) - float(sb.slack.max())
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
