"""Where a laminate's courses are laid: ply stacking, placement on the table, and the mold box.

Ply stacking
------------
Every ply is laid on top of the plies before it. The design tool usually writes all layers on
the mold surface (a flat file has z = 0 everywhere), so the courses of the k-th layer of a file
(k = 1, 2, … in order of first appearance of the ``Layer`` headers, whatever their numbers) are
raised by (k − 1) × ``process.ply_thickness`` along the mold normal: the per-waypoint normals of
a 6-column course, else the laminate +z (the normal the planner presses the tool along for a
3-column course; on a surface tilted by θ the height error of that choice is
t·(1 − cos θ), 0.03 mm at 30° after 4 plies). :func:`resolve_stacking` decides whether the file
already carries the stacking in its z (``stacking="auto"``):

* every waypoint at one height (a flat file): stack (``"ply"``);
* every layer planar, at heights increasing from layer to layer: the file carries it (``"none"``);
* curved: waypoints of layer k that lie (in x, y) within 0.1 mm of a layer-1 waypoint are
  compared; when their height differences agree (interquartile range ≤ one ply) the layers
  share a surface: ``"ply"`` if the median difference is below half a ply, else ``"none"``;
  when they do not agree (the layers are not on one surface, as in the ExampleRik samples) or
  too few waypoints coincide the file is taken as it is (``"none"``, with that reason).

Placement
---------
A laminate can be put elsewhere on the table than the cell's ``laminate_frame`` says: waypoints
p (and normals n) of the laminate frame become ``Rz(yaw) · p + offset`` (``Rz(yaw) · n``): a
rotation by ``yaw_deg`` about the laminate frame's z axis (through its origin), then a
translation by ``offset`` (m, laminate frame axes). Stacking is applied first (it commutes).

Mold box
--------
:class:`MoldBox` is the obstacle transfers between courses must clear: the axis-aligned box (in
the laminate frame) around every placed, stacked waypoint of the file, its top one ply above
the highest waypoint, standing on the table plane (``table_z``, by default the box bottom).
:meth:`MoldBox.gaps` measures tool points against it with the margins of a
:class:`Clearance`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgspec
import numpy as np

from .cell import CellConfig
from .laminate import Course, LaminateIndex

__all__ = [
    "Placement",
    "StackingDecision",
    "Clearance",
    "MoldBox",
    "resolve_stacking",
    "layer_rank",
    "placement_matrix",
    "prepare_course",
    "course_as_laid",
    "tool_points",
    "STACKING_MODES",
]

STACKING_MODES = ("auto", "ply", "none")
#: Heights within this are "the same" (m): files are written with 6 decimals.
_Z_TOL = 1e-6
#: x–y distance under which waypoints of two layers are compared as the same mold point (m).
_MATCH_XY = 1e-4
#: Fewest coincident waypoints needed to compare two layers' surfaces.
_MIN_MATCHES = 20


@dataclass(frozen=True)
class Placement:
    """How a laminate is laid: stacking mode and a placement override (see the module docstring).

    Attributes:
        stacking: ``"auto"``, ``"ply"`` or ``"none"``.
        offset: translation (m) in the laminate frame's axes.
        yaw_deg: rotation about the laminate frame's z axis, degrees.
    """

    stacking: str = "auto"
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.stacking not in STACKING_MODES:
            raise ValueError(f"stacking must be one of {', '.join(STACKING_MODES)}, got {self.stacking!r}")
        off = tuple(float(x) for x in self.offset)
        if len(off) != 3 or not all(math.isfinite(x) for x in off):
            raise ValueError(f"offset must be three finite numbers (m), got {self.offset!r}")
        if not math.isfinite(float(self.yaw_deg)):
            raise ValueError(f"yaw must be finite, got {self.yaw_deg!r}")
        object.__setattr__(self, "offset", off)
        object.__setattr__(self, "yaw_deg", float(self.yaw_deg))

    @property
    def moved(self) -> bool:
        return any(self.offset) or self.yaw_deg != 0.0


@dataclass(frozen=True)
class StackingDecision:
    """The stacking applied to a file: ``mode`` ``"ply"`` or ``"none"`` and why."""

    mode: str
    reason: str


@dataclass(frozen=True)
class Clearance:
    """What a transfer between courses must keep from the mold box and the table (m).

    Attributes:
        margin: every checked tool point (flange, tool middle, tool tip) stays at least this far
            from the mold box during a move.
        table_margin: … and at least this far above the table plane (the approach/retract lifts
            of a course end 12 mm above the surface, outside the box when the course ends at
            the laminate's edge; a move between such ends may stay low).
        height: the retract/descend go to this height above the box top (≥ margin).
        max_vias: most intermediate waypoints inserted to lift a move that dips.
    """

    margin: float = 0.02
    table_margin: float = 0.005
    height: float = 0.05
    max_vias: int = 4

    def __post_init__(self) -> None:
        for name in ("margin", "table_margin", "height"):
            v = float(getattr(self, name))
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"clearance {name} must be a non-negative length (m), got {v}")
        if self.height < self.margin:
            raise ValueError(f"clearance height {self.height} m is below the margin {self.margin} m")


@dataclass(frozen=True)
class MoldBox:
    """The mold and laminate as an axis-aligned box in the laminate frame, on the table plane.

    Attributes:
        lo, hi: (3,) corners, m, laminate frame (placement included).
        table_z: height of the table plane, m, laminate frame.
        base_T_laminate: (4, 4) laminate frame in the robot base frame.
    """

    lo: np.ndarray
    hi: np.ndarray
    table_z: float
    base_T_laminate: np.ndarray = field(repr=False)

    @property
    def top(self) -> float:
        return float(self.hi[2])

    @classmethod
    def from_points(
        cls, points: np.ndarray, cell: CellConfig, top_extra: float | None = None, table_z: float | None = None
    ) -> "MoldBox":
        """Box around waypoints (N, 3) (laminate frame, placed); top raised by ``top_extra``
        (default one ply thickness)."""
        p = np.asarray(points, float).reshape(-1, 3)
        lo = p.min(axis=0)
        hi = p.max(axis=0).copy()
        hi[2] += cell.process.ply_thickness if top_extra is None else float(top_extra)
        return cls(lo, hi, float(lo[2]) if table_z is None else float(table_z), cell.laminate_matrix())

    @classmethod
    def from_index(
        cls,
        index: LaminateIndex,
        cell: CellConfig,
        placement: Placement = Placement(),
        stacking: StackingDecision | None = None,
    ) -> "MoldBox":
        """Box around every course of the file, stacked and placed as ``placement`` says."""
        stacking = stacking or resolve_stacking(index, cell, placement.stacking)
        ranks = {layer: k + 1 for k, layer in enumerate(index.layers())}
        pts = [
            prepare_course(
                index.read(e), ranks[e.layer], cell, stacking.mode, placement.offset, placement.yaw_deg
            ).points
            for e in index.entries
        ]
        return cls.from_points(np.concatenate(pts), cell)

    def to_laminate(self, points_base: np.ndarray) -> np.ndarray:
        """Base-frame points (..., 3) in the laminate frame."""
        R = self.base_T_laminate[:3, :3]
        t = self.base_T_laminate[:3, 3]
        return (np.asarray(points_base, float) - t) @ R

    def gaps(self, points_base: np.ndarray, clearance: Clearance) -> np.ndarray:
        """How far (m) base-frame points (..., 3) are outside the box inflated by ``margin`` and
        above the table plane raised by ``table_margin``: the smaller of the two; ≥ 0 is clear."""
        p = self.to_laminate(points_base)
        out = np.maximum(np.maximum(self.lo - p, p - self.hi), 0.0)
        d_out = np.linalg.norm(out, axis=-1)
        d_in = np.min(np.minimum(p - self.lo, self.hi - p), axis=-1)
        signed = np.where(d_out > 0.0, d_out, -np.maximum(d_in, 0.0))
        return np.minimum(signed - clearance.margin, p[..., 2] - self.table_z - clearance.table_margin)


def tool_points(robot, q: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """Checked points of the tool for joint values q (K, 6): (K, 3, 3) base-frame positions of
    the flange (tool0 origin), the middle of the flange–TCP segment and the TCP (tool tip).

    Positions only, through the OPW model (wrist centre + the wrist rotation applied to three
    vectors): ≈ 5× faster than the full 4×4 :func:`~layla_planner.kinematics.fk`, equal to it
    to round-off (tested).
    """
    from .kinematics import opw_parameters

    prm = opw_parameters(robot)
    th = prm.to_opw(np.atleast_2d(np.asarray(q, float)))
    t1, t2, t3, t4, t5, t6 = th.T
    phi = t2 + t3
    c1, s1 = np.cos(t1), np.sin(t1)
    cp, sp = np.cos(phi), np.sin(phi)
    x1 = prm.a1 + prm.c2 * np.sin(t2) + prm.c3 * sp + prm.a2 * cp
    z = prm.c1 + prm.c2 * np.cos(t2) + prm.c3 * cp - prm.a2 * sp
    cw = np.stack([c1 * x1 - s1 * prm.b, s1 * x1 + c1 * prm.b, z], axis=-1)  # wrist centre
    tool = np.asarray(prm.tool, float)
    tip = np.asarray(tcp, float)[:3, 3]
    local = np.stack((np.zeros(3), 0.5 * tip, tip))  # in tool0
    w = local @ tool[:3, :3].T + tool[:3, 3] + np.array([0.0, 0.0, prm.c4])  # (3, 3) in the wrist frame
    c4_, s4_, c5_, s5_, c6_, s6_ = np.cos(t4), np.sin(t4), np.cos(t5), np.sin(t5), np.cos(t6), np.sin(t6)
    out = np.empty((len(th), 3, 3))
    for i in range(3):
        vx, vy, vz = w[i]
        # R = Rz(t1) Ry(phi) Rz(t4) Ry(t5) Rz(t6), applied right to left
        x, y = c6_ * vx - s6_ * vy, s6_ * vx + c6_ * vy
        x, zz = c5_ * x + s5_ * vz, -s5_ * x + c5_ * vz
        x, y = c4_ * x - s4_ * y, s4_ * x + c4_ * y
        x, zz = cp * x + sp * zz, -sp * x + cp * zz
        x, y = c1 * x - s1 * y, s1 * x + c1 * y
        out[:, i, 0] = cw[:, 0] + x
        out[:, i, 1] = cw[:, 1] + y
        out[:, i, 2] = cw[:, 2] + zz
    return out


# --------------------------------------------------------------------------------------------
# stacking and placement
# --------------------------------------------------------------------------------------------
def layer_rank(index: LaminateIndex, layer: int) -> int:
    """1-based rank of ``layer`` among the file's layers in order of first appearance."""
    layers = index.layers()
    try:
        return layers.index(layer) + 1
    except ValueError:
        index.courses(layer)  # raises the LaminateError listing the layers
        raise


def resolve_stacking(index: LaminateIndex, cell: CellConfig, stacking: str = "auto") -> StackingDecision:
    """The stacking to apply to the file's courses (``"ply"`` or ``"none"``) and why.

    ``"ply"`` and ``"none"`` are returned as asked; ``"auto"`` looks at the file (module docstring).
    """
    if stacking not in STACKING_MODES:
        raise ValueError(f"stacking must be one of {', '.join(STACKING_MODES)}, got {stacking!r}")
    t = cell.process.ply_thickness
    if stacking == "ply":
        return StackingDecision("ply", f"requested: layer k raised by (k−1) × {t * 1e3:g} mm")
    if stacking == "none":
        return StackingDecision("none", "requested: heights as in the file")
    layers = index.layers()
    if len(layers) < 2:
        return StackingDecision("ply", "one layer: nothing to stack")
    z: dict[int, np.ndarray] = {}
    xyz: dict[int, np.ndarray] = {}
    for layer in layers:
        pts = np.concatenate([index.read(e).points for e in index.select(layer)])
        xyz[layer] = pts
        z[layer] = pts[:, 2]
    planar = all(float(np.ptp(z[la])) <= _Z_TOL for la in layers)
    if planar:
        heights = [float(z[la][0]) for la in layers]
        if max(heights) - min(heights) <= _Z_TOL:
            return StackingDecision("ply", f"flat file: layer k raised by (k−1) × {t * 1e3:g} mm")
        if all(b > a + _Z_TOL for a, b in zip(heights, heights[1:])):
            return StackingDecision(
                "none",
                "the file's layers are at increasing heights "
                f"({', '.join(f'{h * 1e3:g}' for h in heights)} mm): "
                "stacking taken from the file",
            )
        return StackingDecision(
            "none",
            "the file's layers are planar at unordered heights "
            f"({', '.join(f'{h * 1e3:g}' for h in heights)} mm): "
            "heights taken as they are (--stacking ply to stack anyway)",
        )
    from scipy.spatial import cKDTree

    ref = xyz[layers[0]]
    tree = cKDTree(ref[:, :2])
    offsets = []
    for layer in layers[1:]:
        d, i = tree.query(xyz[layer][:, :2], distance_upper_bound=_MATCH_XY)
        m = np.isfinite(d)
        if m.sum() < _MIN_MATCHES:
            return StackingDecision(
                "none",
                f"curved file whose layer {layer} shares too few points "
                f"with layer {layers[0]} to compare their heights: heights "
                "taken as they are (--stacking ply to stack anyway)",
            )
        dz = xyz[layer][m, 2] - ref[i[m], 2]
        q25, q50, q75 = np.percentile(dz, [25, 50, 75])
        if q75 - q25 > t:
            return StackingDecision(
                "none",
                f"curved file whose layers {layers[0]} and {layer} are not on "
                f"one surface (heights differ by {q25 * 1e3:.1f}…{q75 * 1e3:.1f} mm "
                "where they meet): heights taken as they are (--stacking ply "
                "to stack anyway)",
            )
        offsets.append(float(q50))
    if all(abs(o) < 0.5 * t for o in offsets):
        return StackingDecision("ply", f"all layers on one mold surface: layer k raised by (k−1) × {t * 1e3:g} mm")
    return StackingDecision(
        "none",
        "the file's layers are already raised above each other "
        f"({', '.join(f'{o * 1e3:.3g}' for o in offsets)} mm): stacking taken "
        "from the file",
    )


def placement_matrix(offset=(0.0, 0.0, 0.0), yaw_deg: float = 0.0) -> np.ndarray:
    """4×4 transform of the placement override, in the laminate frame: ``Rz(yaw)`` then ``offset``."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = np.asarray(offset, float)
    return T


def prepare_course(
    course: Course,
    layer_rank: int,
    cell: CellConfig,
    stacking: str = "ply",
    offset=(0.0, 0.0, 0.0),
    yaw_deg: float = 0.0,
) -> Course:
    """The course as it is laid: raised for its ply, then placed (module docstring).

    Args:
        course: as read from the file.
        layer_rank: k, the 1-based rank of the course's layer in the file (:func:`layer_rank`).
        cell: for ``process.ply_thickness``.
        stacking: ``"ply"`` (raise by (k − 1) × thickness along the normals) or ``"none"``; resolve
            ``"auto"`` once per file with :func:`resolve_stacking`.
        offset (m), yaw_deg: placement override.

    Returns:
        A new :class:`Course` (same source, numbers and lines; read-only arrays), or ``course``
        itself when nothing changes.
    """
    if stacking not in ("ply", "none"):
        raise ValueError(
            f"stacking must be 'ply' or 'none' here (resolve 'auto' with resolve_stacking), got {stacking!r}"
        )
    k = int(layer_rank)
    if k < 1:
        raise ValueError(f"layer rank must be ≥ 1, got {layer_rank}")
    lift = (k - 1) * cell.process.ply_thickness if stacking == "ply" else 0.0
    moved = any(float(x) for x in offset) or float(yaw_deg) != 0.0
    if lift == 0.0 and not moved:
        return course
    pts = np.array(course.points, float)
    nrm = None if course.normals is None else np.array(course.normals, float)
    if lift:
        pts += lift * (nrm if nrm is not None else np.array([0.0, 0.0, 1.0]))
    if moved:
        T = placement_matrix(offset, yaw_deg)
        pts = pts @ T[:3, :3].T + T[:3, 3]
        if nrm is not None:
            nrm = nrm @ T[:3, :3].T
    pts.flags.writeable = False
    if nrm is not None:
        nrm.flags.writeable = False
    return msgspec.structs.replace(course, points=pts, normals=nrm)


def course_as_laid(
    index: LaminateIndex,
    layer: int,
    course: int,
    cell: CellConfig,
    placement: Placement = Placement(),
    stacking: StackingDecision | None = None,
) -> Course:
    """One course of a laminate as the cell lays it: stacked (``placement.stacking``, ``auto``
    resolved for the whole file) and placed. The one definition the daemon, ``layla report`` and
    ``layla view`` share, so that what is re-planned is what was laid."""
    stacking = stacking or resolve_stacking(index, cell, placement.stacking)
    return prepare_course(
        index.read(layer, course), layer_rank(index, layer), cell, stacking.mode, placement.offset, placement.yaw_deg
    )
