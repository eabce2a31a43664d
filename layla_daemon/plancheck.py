"""Does a trajectory from the bus belong to the course the daemon asked for?

The reply's job id and waypoint digest (:func:`layla_planner.messages.waypoint_digest`) name the
request; a planner that answers with a valid trajectory of another course may copy both, so the
geometry decides: by forward kinematics, every deposit tick's TCP must lie on the requested
waypoints' polyline (within :data:`PATH_TOL`), starting at its first waypoint and ending at its
last (reversed: the other way round). Runs in the daemon's worker process (pure, picklable
arguments; the robot model is cached there).
"""

from __future__ import annotations

import msgspec
import numpy as np

from layla_planner.trajectory import DEPOSIT, decode
from layla_planner.verify import polyline_distance, tcp_frames_laminate

#: Largest distance of a deposit tick's TCP from the requested waypoints' polyline, m.
PATH_TOL = 0.002
#: Largest distance of the deposit's ends from the course's end waypoints, m.
END_TOL = 0.005
#: Deposit ticks checked at most (evenly spaced, ends included).
MAX_TICKS = 4000


_robots: dict[tuple, object] = {}


def _robot(cell):
    key = (cell.robot.model, repr(cell.robot.acc_max), repr(cell.robot.jerk_max))
    if key not in _robots:
        _robots[key] = cell.robot_model()
    return _robots[key]


def check_course_match(
    cell,
    blob: bytes,
    layer: int,
    course: int,
    reversed: bool,
    points: bytes,
    lines: bytes = b"",
    repair: bool = False,
    on_mold: bool = False,
) -> list[str]:
    """Why the encoded trajectory ``blob`` is not one of this course (empty: it is).

    ``points``: the requested waypoints, (N, 3) float64 bytes, m, laminate frame (as laid).
    ``repair``: the planner was asked to repair export defects: the course is checked against
    the waypoints as :func:`layla_planner.defects.screen_course` repairs them. ``on_mold``: it
    was laid on a mold surface, whose heights may differ from the waypoints' by up to
    ``process.max_height_correction`` (added to the tolerances).
    """
    traj = decode(blob)
    problems = []
    if (traj.layer, traj.course, bool(traj.reversed)) != (layer, course, bool(reversed)):
        problems.append(
            f"trajectory of another course (it says L{traj.layer} C{traj.course}"
            f"{' reversed' if traj.reversed else ''}; asked for L{layer} C{course}"
            f"{' reversed' if reversed else ''})"
        )
        return problems
    dep = np.flatnonzero(traj.phase_array() == DEPOSIT)
    if dep.size < 2:
        return ["trajectory without a deposit"]
    if dep.size > MAX_TICKS:
        dep = dep[np.unique(np.linspace(0, dep.size - 1, MAX_TICKS).round().astype(int))]
    sub = traj.q_array()[dep]
    t_sub = msgspec.structs.replace(traj, n=len(sub), q=np.ascontiguousarray(sub, "<f8").tobytes())
    p = tcp_frames_laminate(t_sub, _robot(cell), cell)[:, :3, 3]
    wp = np.frombuffer(points, "<f8").reshape(-1, 3)
    if repair:
        from layla_planner.defects import screen_course
        from layla_planner.laminate import Course
        from layla_planner.pathsearch import PlanningError

        ln = np.frombuffer(lines, "<i8") if lines else np.arange(1, len(wp) + 1)
        try:
            wp = screen_course(
                Course(source="", layer=layer, course=course, line=int(ln[0]), points=wp, normals=None, lines=ln),
                cell.process.min_course_length,
                True,
            )[0].points
        except PlanningError as e:
            return [f"trajectory of a course that cannot be repaired ({e})"]
    slack = cell.process.max_height_correction if on_mold else 0.0
    d = polyline_distance(p, wp)
    if float(d.max()) > PATH_TOL + slack:
        problems.append(
            f"trajectory of another course: its deposit passes {d.max() * 1e3:.1f} mm from the "
            f"requested waypoints (at most {(PATH_TOL + slack) * 1e3:g} mm)"
        )
        return problems
    a, b = (wp[-1], wp[0]) if reversed else (wp[0], wp[-1])
    e0, e1 = float(np.linalg.norm(p[0] - a)), float(np.linalg.norm(p[-1] - b))
    if max(e0, e1) > END_TOL + slack:
        problems.append(
            f"trajectory of another course: its deposit starts {e0 * 1e3:.1f} mm and ends "
            f"{e1 * 1e3:.1f} mm from the requested course's ends (at most {(END_TOL + slack) * 1e3:g} mm)"
        )
    return problems
