"""Lint a laminate without planning it (``layla check``): defects, steering, reach, spacing, gaps.

Per course: the export defects of :mod:`.defects` (with file and line; with what the course's
layer shows about it, :mod:`.layer_checks`: mis-paired straight courses, duplicate and
overlapping courses), the tightest steering
radius of the smoothed course (the planner's own fit, :func:`~.fitting.fit_centerline`, on the
repaired waypoints when a repair is certain), its deviation from the waypoints, and — unless
switched off — whether the robot reaches it in the cell's placement (the planner's joint-path
search, :func:`~.pathsearch.search`, on the course's tool path). Per layer: the spacing of
neighbouring courses and the change of gap/overlap the smoothing makes (:mod:`.coverage`). On a
curved mold (the cell's ``[mold] mesh``, else the surface reconstructed from the waypoints, as
``layla plan --repair`` builds it) it also measures how deep the roller would be in the mold
outside its contact patch along the course's tool path (the planner's own check,
:func:`~.planner.roller_sink_note`), with the planner's warning where that exceeds
``process.roller_compliance``.

Heavy parts take the cell; everything returns plain data for the CLI to print or dump.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .cell import CellConfig
from .coverage import LayerGaps, centerline_samples, laminate_gaps
from .defects import Defect, DefectKind, find_defects, repair_course
from .fitting import CourseFit, fit_centerline
from .laminate import Course, LaminateIndex
from .layer_checks import layer_evidence
from .pathsearch import PlanningError

__all__ = ["CourseCheck", "LaminateCheck", "check_laminate", "count_defects"]


@dataclass
class CourseCheck:
    """What ``layla check`` found on one course (SI units)."""

    layer: int
    course: int
    line: int
    waypoints: int
    length: float
    defects: list[Defect]
    repaired: Course | None = None
    """The course after its certain repairs (``None``: nothing to repair, or not certain)."""
    steering_radius: float | None = None
    """Tightest in-plane turning radius of the smoothed course, m (``inf`` for a straight one)."""
    fit_max_dev: float | None = None
    reach: str = ""
    """``ok``, ``not checked`` or the planner's reason the robot cannot lay it."""
    min_distance: float | None = None
    """Reach check: smallest distance between two collision bodies (arm, head, table, mold box,
    obstacles) over the joint path's samples, m (negative: they collide); None: not checked."""
    closest: str = ""
    """Reach check: which pair and where (``head–table 50.0 mm at arc length 12.0 mm``, or the
    collision)."""
    roller_sink: float | None = None
    """How deep the roller would be in the mold outside its contact patch, m (from the start of
    the approach to the end of the retract, as the planner measures it); None: a flat mold, six
    columns or no fit (not measured)."""
    roller: str = ""
    """Where and why when ``roller_sink`` exceeds ``process.roller_compliance`` (the planner's
    warning), else ''."""
    laid: np.ndarray | None = field(default=None, repr=False)
    """Smoothed centerline samples (K, 3), file frame."""

    @property
    def blocking(self) -> bool:
        return any(d.blocking for d in self.defects)

    def to_dict(self) -> dict:
        r = self.steering_radius
        return {
            "layer": self.layer,
            "course": self.course,
            "line": self.line,
            "waypoints": self.waypoints,
            "length": self.length,
            "steering_radius": None if r is None or not np.isfinite(r) else r,
            "fit_max_dev": self.fit_max_dev,
            "reach": self.reach,
            "min_distance": self.min_distance,
            "closest": self.closest,
            "roller_sink": self.roller_sink,
            "roller": self.roller,
            "repairable": self.repaired is not None,
            "defects": [d.to_dict() for d in self.defects],
        }


@dataclass
class LaminateCheck:
    source: str
    courses: list[CourseCheck]
    layers: list[LayerGaps]

    @property
    def defects(self) -> list[Defect]:
        return [d for c in self.courses for d in c.defects]

    def repaired_courses(self, index: LaminateIndex) -> list[Course]:
        """Every course of the file, repaired where a repair is certain, in file order."""
        by_key = {(c.layer, c.course): c for c in self.courses}
        out = []
        for e in index.entries:
            cc = by_key.get((e.layer, e.course))
            out.append(cc.repaired if cc is not None and cc.repaired is not None else index.read(e))
        return out

    def to_dict(self) -> dict:
        ds = self.defects
        return {
            "laminate": self.source,
            "units": "SI: m, rad (angles in *_deg: degrees)",
            "totals": {
                "courses": len(self.courses),
                "defects": len(ds),
                "courses_with_defects": sum(1 for c in self.courses if c.defects),
                "blocking": sum(1 for c in self.courses if c.blocking),
                "repairable": sum(1 for c in self.courses if c.repaired is not None),
                "unreachable": sum(1 for c in self.courses if c.reach not in ("ok", "not checked", "")),
                "roller_sink_over_compliance": sum(1 for c in self.courses if c.roller),
            },
            "courses": [c.to_dict() for c in self.courses],
            "layers": [lg.summary() for lg in self.layers],
        }


def _reach(course: Course, fit: CourseFit, cell: CellConfig, robot, collision=None):
    """``ok`` or why the planner's joint-path search cannot follow the course's tool path; and,
    with a collision model, its report over the joint path's samples (None without)."""
    from .pathsearch import search
    from .planner import SEARCH_SPACING, _with_waypoint, course_tool_path, flange_poses
    from .transforms import inverse

    proc = cell.process
    path = course_tool_path(fit, course.normals, None, 0.0, proc)
    n = int(np.clip(np.ceil((path.s_end - path.s_start) / SEARCH_SPACING), 12, 400)) + 1
    s = np.linspace(path.s_start, path.s_end, n)
    name = f"layer {course.layer} course {course.course}"
    try:
        jp = search(
            robot, flange_poses(path, s, cell.laminate_matrix(), inverse(cell.tcp_matrix())), s, cell.home(), name
        )
    except PlanningError as e:
        return _with_waypoint(e, fit, course, False).what, None
    if collision is None:
        return "ok", None
    from .collision import check_samples, contact_mask, gap_text
    from .trajectory import APPROACH, DEPOSIT, RETRACT

    phase = np.where(jp.s < 0.0, APPROACH, np.where(jp.s > path.length, RETRACT, DEPOSIT))
    rep = check_samples(collision, jp.q, contact_mask(phase, jp.s, proc.extension_length), stride=1)
    i = rep.index if rep.index is not None else rep.closest_index
    where = f"at arc length {float(jp.s[i]) * 1e3:.1f} mm"
    d = rep.distance
    if rep.ok:
        text = f"{rep.pair[0]}–{rep.pair[1]} {d * 1e3:.1f} mm {where}"
    else:
        text = f"{rep.pair[0]} collides with {rep.pair[1]} {where}: {gap_text(d)}"
    return "ok", (rep, text)


def _roller(course: Course, mold, cell: CellConfig) -> tuple[float | None, str]:
    """How deep the roller would be in ``mold`` outside its contact patch along the tool path the
    planner builds for ``course`` (placed; waypoints lifted onto the surface, roller along its
    normal) and the planner's warning beyond the compliance: (depth m or None, note)."""
    from .planner import course_tool_path, roller_sink_note

    if mold is None or mold.source == "flat" or course.normals is not None:
        return None, ""
    proc = cell.process
    surface, offset = mold.surface_of(course.layer), mold.offset(course.layer)
    foot, normals = surface.lift(course.points, offset)
    try:
        fit = fit_centerline(foot, proc.fit_tolerance, min_radius=proc.min_steering_radius, normals=normals)
    except ValueError:
        return None, ""
    return roller_sink_note(course_tool_path(fit, None, surface, offset, proc), surface, offset, proc)


def check_laminate(
    index: LaminateIndex, cell: CellConfig, *, reach: bool = True, placement=None, progress=None, mold=None
) -> LaminateCheck:
    """Check every course of ``index`` (see the module docstring).

    Args:
        index: the laminate.
        cell: process settings (min course length, fit tolerance, steering radius), placement and robot.
        reach: run the reach check (the planner's joint-path search per course).
        placement: :class:`~.placement.Placement` for the reach check (default: the cell's, stacking auto).
        progress: called with each :class:`CourseCheck` as it is done.
        mold: the :class:`~.surface.Mold` to measure the roller on (default: the cell's
            ``[mold] mesh``, else reconstructed from the repaired waypoints, in the placement).
    """
    from .placement import Placement, prepare_course, resolve_stacking

    proc = cell.process
    placement = placement or Placement()
    robot = cell.robot_model() if reach else None
    stacking = resolve_stacking(index, cell, placement.stacking)
    ranks = {layer: k + 1 for k, layer in enumerate(index.layers())}
    if mold is None:
        from .surface import laminate_mold

        mold = laminate_mold(
            index, cell, stacking.mode, placement.offset, placement.yaw_deg, mesh=cell.mold.mesh, repair=True
        )
    collision = None
    if reach:
        from .collision import cell_collision_model
        from .placement import MoldBox

        collision = cell_collision_model(cell, MoldBox.from_index(index, cell, placement, stacking), robot)
    checks: list[CourseCheck] = []
    evidence = layer_evidence([index.read(e) for e in index.entries])
    for e in index.entries:
        c = index.read(e)
        layer = evidence.get((e.layer, e.course))
        defects = find_defects(c, proc.min_course_length, layer)
        fixed, done = repair_course(c, defects, proc.min_course_length, layer)
        cc = CourseCheck(
            e.layer,
            e.course,
            e.first_line,
            e.n_points,
            float(np.linalg.norm(np.diff(c.points, axis=0), axis=1).sum()),
            defects,
            repaired=fixed if done else None,
        )
        use = fixed  # the repaired course when certain, else as given
        fit = None
        try:
            if not any(d.kind is DefectKind.NOT_METRES for d in defects):  # (a fit in mm runs out of memory)
                fit = fit_centerline(use.points, proc.fit_tolerance, min_radius=proc.min_steering_radius)
        except ValueError:
            pass
        if fit is not None:
            cc.steering_radius = 1.0 / fit.max_curvature if fit.max_curvature > 0 else float("inf")
            cc.fit_max_dev = fit.max_dev
            cc.laid = centerline_samples(fit.spline, float(fit.u[-1]))
        laid = fit is not None and not any(d.blocking and not d.certain for d in defects)
        placed = (
            prepare_course(use, ranks[e.layer], cell, stacking.mode, placement.offset, placement.yaw_deg)
            if laid
            else None
        )
        if placed is not None:
            cc.roller_sink, cc.roller = _roller(placed, mold, cell)
        if not reach or placed is None:
            cc.reach = "not checked"  # or not laid anyway (too short, no certain repair)
        else:
            pfit = (
                fit
                if placed is use
                else fit_centerline(placed.points, proc.fit_tolerance, min_radius=proc.min_steering_radius)
            )
            cc.reach, col = _reach(placed, pfit, cell, robot, collision)
            if col is not None:
                cc.min_distance = float(col[0].distance) if np.isfinite(col[0].distance) else None
                cc.closest = col[1]
        checks.append(cc)
        if progress is not None:
            progress(cc)
    centerlines = {
        (cc.layer, cc.course): (
            cc.repaired.points if cc.repaired is not None else index.read(cc.layer, cc.course).points,
            cc.laid,
        )
        for cc in checks
        if cc.laid is not None and not (cc.blocking and cc.repaired is None)
    }
    layers = laminate_gaps({layer: index.courses(layer) for layer in index.layers()}, centerlines)
    return LaminateCheck(index.source, checks, layers)


def count_defects(index: LaminateIndex, min_length: float) -> int:
    """How many defects the courses of ``index`` have, each found with what its layer shows
    (``layla check --repair``: what is left in the repaired file)."""
    courses = [index.read(e) for e in index.entries]
    evidence = layer_evidence(courses)
    return sum(len(find_defects(c, min_length, evidence.get((c.layer, c.course)))) for c in courses)
