"""Export defects of a course, found by name, and the repairs that are certain.

Design tools hand over courses with defects that no smoothing can fix, only identify:

``columns_sorted`` / ``reversed_pairing``
    The x column is stored in reverse order relative to the y column: row i holds
    ``(x[n−1−i], y[i])``. A ``−θ`` course then reads as its mirror image, a zig-zag around the
    ``+θ`` diagonal (in ExampleAndreFlat layers 2 and 4 each column was sorted ascending on its
    own: ``columns_sorted``; the same mix-up without sorted columns is ``reversed_pairing``).
    Smoothing it lays fibres at the wrong angle, so the course is refused, or with ``repair``
    re-paired. Reversing y instead of x gives the same course in the other direction, so one
    candidate covers both mirror images. Found when the re-paired course is smoother by a large
    factor in *two* independent measures (in-plane 3-point residual and total turning angle,
    both ≥ :data:`PAIRING_FACTOR`) and the residual it removes is more than noise can explain
    (:data:`PAIRING_MIN_EXCESS`), or the re-paired course is exactly smooth
    (:data:`PAIRING_EXACT_EXCESS`); a clean course re-paired that way becomes rougher, so clean
    courses are not flagged. (A straight, evenly spaced course and its mirror image cannot be
    told apart from the course alone; its layer tells them apart, :mod:`.layer_checks`.) Detection is in the plane of the file (x, y): heights do
    not take part (terraced heights would mislead it). The repair is certain when the course
    is planar (or its heights clearly belong to one of the columns) and carries no normals
    that vary.
``duplicate`` / ``near_duplicate``
    Consecutive waypoints closer than :data:`DUPLICATE_TOL` (1 µm) / :data:`NEAR_DUPLICATE_TOL`
    (0.1 mm). The planner copes (the fit merges them), so they do not stop planning; the repair
    (drop the later one, keep the course ends) is certain.
``revisited``
    A waypoint coinciding with a non-neighbouring one: the course comes back on itself. Not laid,
    no certain repair.
``out_of_order``
    The in-plane direction of travel turns back by more than :data:`REVERSAL_DEG` (120°) from
    one step to the next, both steps longer than :data:`OUT_OF_ORDER_MIN_STEP` (2 mm) and 6 σ
    of the waypoint noise (clean courses of the shipped files turn by at most 12° there): rows
    stored out of order, e.g. two rows exchanged. Not laid, no certain repair.
``short_course``
    A course shorter than ``process.min_course_length`` (default 20 mm): not laid, no repair.
``not_metres``
    A waypoint coordinate beyond :data:`MAX_COORDINATE` (50 m): the file is not in metres
    (millimetres, most likely). Not laid, no repair; the other checks are skipped (and such a
    course takes no part in a reconstructed mold).
``normals_into_mold``
    Six-column courses whose normals point down (z < 0), into the mold: the sign flipped on
    export. Not laid as given; the repair (flip them) is certain when each such normal is
    clearly downward (z < −:data:`NORMAL_FLIP_MIN`).
``height_terrace``
    Heights that climb in steps (≥ :data:`TERRACE_STEP`, 0.5 mm, over a short in-plane
    distance) where the design mesh's lines are crossed. Reported; the course is planned (the
    heights are the mold surface's business), no repair here.

``duplicate_course`` / ``courses_overlap``
    Found from the course's layer (:mod:`.layer_checks`, passed in as a :class:`LayerEvidence`):
    a course lying on another of its layer over nearly its whole length is a copy (blocking, no
    repair: which one is meant is the designer's call); a crossing or a stretch on another is
    reported and laid. The layer also finds the mis-pairing of straight, evenly spaced courses
    that the course alone cannot (``columns_sorted``, ``figures["found_in_layer"]``).

Everything is pure: :func:`find_defects` takes a :class:`~layla_planner.laminate.Course` and
returns typed :class:`Defect` results (waypoint index, file line, message, whether the repair is
certain, the waypoints after the repair); :func:`repair_course` applies the certain repairs;
:func:`screen_course` is the planner's gate (refuse, or repair and report). Units: metres.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import msgspec
import numpy as np

from .laminate import Course
from .pathsearch import Failure, PlanningError
from .transforms import row_norms

__all__ = [
    "DefectKind",
    "Defect",
    "CourseOverlap",
    "LayerEvidence",
    "overlap_warnings",
    "columns_sorted",
    "pairing_evident",
    "find_defects",
    "repair_course",
    "screen_course",
    "course_length",
    "waypoint_radius",
    "PAIRING_FACTOR",
    "DUPLICATE_TOL",
    "NEAR_DUPLICATE_TOL",
    "TERRACE_STEP",
    "DEFAULT_MIN_COURSE_LENGTH",
]

#: Both roughness measures must drop by at least this factor for a re-pairing to be found.
PAIRING_FACTOR = 2.5
#: … and the re-pairing must remove at least this much 3-point residual (RMS, m): a straight,
#: evenly spaced course and its mirror image are equally plausible, and waypoint noise alone
#: (σ ≤ 0.07 mm in real exports) makes one of them look smoother by up to ≈ 0.1 mm; the
#: mis-paired courses of ExampleAndreFlat lose 0.36–4.7 mm.
PAIRING_MIN_EXCESS = 0.15e-3
#: … or the re-paired course is smooth to within :data:`_ROUGH_FLOOR` (1 µm: exact, as no noise
#: leaves it) while the course as given is rougher by at least this (m): a noise-free export
#: whose re-pairing is exactly smooth (a straight −θ course stored with sorted columns, 0.08 mm
#: residual as given) is mis-paired, however small its zig-zag.
PAIRING_EXACT_EXCESS = 20e-6
#: Consecutive waypoints closer than this are duplicates (m).
DUPLICATE_TOL = 1e-6
#: … closer than this near-duplicates (m).
NEAR_DUPLICATE_TOL = 1e-4
#: Smallest height step counted as a terrace (m).
TERRACE_STEP = 0.5e-3
#: A terrace riser is steeper than this many times the course's median slope (and than 0.1).
TERRACE_STEEPNESS = 5.0
#: A turn of the in-plane travel direction sharper than this between two steps is a reversal (deg)…
REVERSAL_DEG = 120.0
#: … counted between steps at least this long (m) and 6 σ of the waypoint noise.
OUT_OF_ORDER_MIN_STEP = 2e-3
#: Waypoint coordinates beyond this (m, from the laminate origin) are not metres of a robot
#: cell: the file is in another unit (millimetres, most likely).
MAX_COORDINATE = 50.0
#: A given normal with a z component below this points into the mold (the laminate +z is the
#: side the roller comes from); flipping it is certain when every such normal's z is below
#: −:data:`NORMAL_FLIP_MIN` (clearly downward, not a near-vertical wall).
NORMAL_FLIP_MIN = 0.05
#: An overlap with another course shorter than this (m) is a crossing.
OVERLAP_CROSSING_LENGTH = 10e-3
#: Given normals whose median angle to the course's direction of travel is below this (deg) lie
#: along the course, not across it (a mold normal is perpendicular to every course on it).
NORMAL_ALONG_MAX_DEG = 45.0
#: … the direction of travel measured over chords at least this long (m), so that height
#: terraces (1–4 mm risers) do not tilt it much.
NORMAL_ALONG_CHORD = 10e-3
#: Default of ``process.min_course_length`` (m).
DEFAULT_MIN_COURSE_LENGTH = 0.020
#: Floors of the roughness measures (m, rad): below them a course counts as straight.
_ROUGH_FLOOR = 1e-6
_TURN_FLOOR = 1e-3

REPAIR_HINT = "--repair would fix it (layla plan --repair, or layla check FILE --repair --out FIXED.txt)"


class DefectKind(enum.Enum):
    """What is wrong (the value is the short user-facing name)."""

    COLUMNS_SORTED = "columns sorted independently"
    REVERSED_PAIRING = "reversed pairing"
    DUPLICATE = "duplicate waypoints"
    NEAR_DUPLICATE = "near-duplicate waypoints"
    REVISITED = "course comes back on itself"
    OUT_OF_ORDER = "waypoints out of order"
    SHORT_COURSE = "course too short"
    HEIGHT_TERRACE = "height terraces"
    NOT_METRES = "coordinates not in metres"
    NORMALS_INTO_MOLD = "normals point into the mold"
    NORMALS_ALONG_COURSE = "normals along the course"
    DUPLICATE_COURSE = "duplicate course"
    STACKED_COURSES = "courses above one another"
    COURSES_OVERLAP = "courses overlap"


#: Kinds that stop a course from being laid as given.
BLOCKING = frozenset(
    {
        DefectKind.COLUMNS_SORTED,
        DefectKind.REVERSED_PAIRING,
        DefectKind.REVISITED,
        DefectKind.OUT_OF_ORDER,
        DefectKind.SHORT_COURSE,
        DefectKind.NOT_METRES,
        DefectKind.NORMALS_INTO_MOLD,
        DefectKind.NORMALS_ALONG_COURSE,
        DefectKind.DUPLICATE_COURSE,
        DefectKind.STACKED_COURSES,
    }
)


@dataclass(frozen=True)
class CourseOverlap:
    """Where a course lies on, or crosses, another course of its layer (m, laminate frame):
    its tow centerline comes within :data:`~layla_planner.layer_checks.OVERLAP_TOL` of the
    other's, so the two tows lie on each other there."""

    other: int
    """The other course's number (same layer)."""
    length: float
    """Length of this course that close to the other (m)."""
    fraction: float
    """… as a fraction of this course's length."""
    closest: float
    """Smallest distance between the two centerlines (m)."""
    index: int
    """Row of this course (as given) nearest the closest place."""
    xy: tuple[float, float]
    """The closest place, x and y in the laminate frame (m)."""
    duplicate: bool = False
    """This course is a copy of the other (lies on it over nearly all its length; of two copies
    of each other, the later in the file): not laid."""
    stacked: bool = False
    """In plan view this course lies on the other over nearly all its length, but apart from it
    in space (``closest``: the median distance): one is above the other."""


@dataclass(frozen=True)
class LayerEvidence:
    """What the courses of a layer together show about one of them
    (:func:`~layla_planner.layer_checks.layer_evidence`)."""

    mirrored: str = ""
    """Non-empty: the course's columns were sorted on their own, which the course alone does not
    show (a straight, evenly spaced course and its mirror image are equally smooth) but its layer
    does; says how."""
    overlaps: tuple[CourseOverlap, ...] = ()


@dataclass(frozen=True, eq=False)
class Defect:
    """One defect of one course.

    Attributes:
        kind: what is wrong.
        layer, course: header numbers of the course.
        index: 0-based index of the first waypoint concerned (in the course as given).
        line: its 1-based line in ``source`` (0 when unknown).
        source: the laminate file.
        message: user-facing description (what, where, how big, what the repair does).
        certain: a repair exists and is certain (applied by :func:`repair_course`).
        blocking: the course is not laid as given.
        repaired: with ``certain``, the course's waypoints (M, 3) after this repair and the
            earlier ones of the same course; else ``None``.
        repaired_lines: (M,) file line of each repaired waypoint (the line its y value came from).
        repaired_normals: (M, 3) normals after the repair, or ``None``.
        figures: numbers behind the message (SI units), for programs and ``--json``.
    """

    kind: DefectKind
    layer: int
    course: int
    index: int
    line: int
    source: str
    message: str
    certain: bool
    blocking: bool
    repaired: np.ndarray | None = None
    repaired_lines: np.ndarray | None = None
    repaired_normals: np.ndarray | None = None
    figures: dict | None = None

    @property
    def where(self) -> str:
        return f"{self.source}:{self.line}" if self.line else self.source

    def to_dict(self) -> dict:
        """Plain JSON-able dict (no waypoint arrays)."""
        return {
            "kind": self.kind.name.lower(),
            "name": self.kind.value,
            "layer": self.layer,
            "course": self.course,
            "index": self.index,
            "line": self.line,
            "message": self.message,
            "certain": self.certain,
            "blocking": self.blocking,
            "figures": self.figures or {},
        }


# --------------------------------------------------------------------------------------------
# measures
# --------------------------------------------------------------------------------------------
def _distinct(p: np.ndarray, tol: float = DUPLICATE_TOL) -> np.ndarray:
    """Rows of p without consecutive repeats closer than ``tol``."""
    if len(p) < 2:
        return p
    keep = np.concatenate(([True], row_norms(np.diff(p, axis=0)) >= tol))
    return p[keep]


def lateral_roughness(xy: np.ndarray) -> float:
    """RMS distance (m) of each waypoint from the chord through its two neighbours (plane)."""
    p = _distinct(np.asarray(xy, float)[:, :2])
    if len(p) < 3:
        return 0.0
    a, b, c = p[:-2], p[1:-1], p[2:]
    ac = c - a
    cross = np.abs(ac[:, 0] * (b - a)[:, 1] - ac[:, 1] * (b - a)[:, 0])
    return float(np.sqrt(np.mean((cross / np.maximum(row_norms(ac), 1e-15)) ** 2)))


def total_turning(xy: np.ndarray) -> float:
    """Sum of |heading changes| (rad) along the in-plane polyline."""
    p = _distinct(np.asarray(xy, float)[:, :2])
    if len(p) < 3:
        return 0.0
    d = np.diff(p, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return float(np.abs(np.angle(np.exp(1j * np.diff(h)))).sum())


def course_length(points: np.ndarray) -> float:
    """Length of the waypoint polyline, m."""
    p = np.asarray(points, float)
    return float(row_norms(np.diff(p, axis=0)).sum()) if len(p) > 1 else 0.0


#: Chord between the waypoints :func:`waypoint_radius` takes (m): long enough that waypoint noise
#: (σ ≤ 0.07 mm in real exports) cannot fake a turn tighter than ~0.5 m.
RADIUS_CHORD = 15e-3


def waypoint_radius(points: np.ndarray, chord: float = RADIUS_CHORD) -> tuple[float, int]:
    """The tightest in-plane turning radius (m) of the waypoints themselves, and the index of the
    waypoint where it is: circles through waypoints about ``chord`` apart (x, y of the laminate
    frame). ``(inf, 0)`` when the course is straight or too short to tell."""
    p = np.asarray(points, float)[:, :2]
    keep = [0]
    for i in range(1, len(p)):
        if np.linalg.norm(p[i] - p[keep[-1]]) >= chord:
            keep.append(i)
    if len(keep) < 3:
        return float("inf"), 0
    k = np.asarray(keep)
    a, b, c = p[k[:-2]], p[k[1:-1]], p[k[2:]]
    ab, bc, ca = (row_norms(x) for x in (b - a, c - b, a - c))
    area2 = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    r = ab * bc * ca / np.maximum(2.0 * area2, 1e-300)
    j = int(np.argmin(r))
    return float(r[j]), int(k[j + 1])


def _heading_deg(p: np.ndarray) -> float:
    d = p[-1, :2] - p[0, :2]
    return float(np.degrees(np.arctan2(d[1], d[0])))


def _ply_angle(deg: float) -> float:
    """A fibre direction as a ply angle in (−90°, 90°]."""
    a = (deg + 90.0) % 180.0 - 90.0
    return 90.0 if a == -90.0 else a


def _s_xy(p: np.ndarray) -> np.ndarray:
    return np.concatenate(([0.0], np.cumsum(row_norms(np.diff(p[:, :2], axis=0)))))


def _height_roughness(p: np.ndarray) -> float:
    """RMS second-difference residual of z against in-plane arc length (m)."""
    keep = np.concatenate(([True], row_norms(np.diff(p[:, :2], axis=0)) >= DUPLICATE_TOL))
    q = p[keep]
    if len(q) < 3:
        return 0.0
    s, z = _s_xy(q), q[:, 2]
    w = (s[1:-1] - s[:-2]) / np.maximum(s[2:] - s[:-2], 1e-15)
    return float(np.sqrt(np.mean((z[1:-1] - (z[:-2] + w * (z[2:] - z[:-2]))) ** 2)))


# --------------------------------------------------------------------------------------------
# the checks (each on the waypoints after the earlier repairs)
# --------------------------------------------------------------------------------------------
@dataclass
class _State:
    """The course being inspected: waypoints after the repairs so far, with their lines."""

    points: np.ndarray
    lines: np.ndarray
    normals: np.ndarray | None
    index: np.ndarray  # row of the course as given each waypoint comes from (its y value)
    repairable: bool = True  # False once a defect without a certain repair was found


def columns_sorted(p: np.ndarray) -> bool:
    """Both in-plane columns of waypoints ``p`` (N, ≥2) ascending (non-decreasing)."""
    return bool(np.all(np.diff(p[:, 0]) >= 0) and np.all(np.diff(p[:, 1]) >= 0))


def pairing_evident(p: np.ndarray) -> bool:
    """The course alone shows the x column stored in reverse order relative to y: re-paired as
    ``(x[n−1−i], y[i])`` it is far smoother (the test of ``columns_sorted`` /
    ``reversed_pairing`` above). ``p``: (N, ≥2) waypoints, m."""
    if len(p) < 3:
        return False
    return _pairing_measures(p)[0]


def _pairing_measures(p: np.ndarray) -> tuple[bool, np.ndarray, float, float, float, float]:
    q = p.copy()
    q[:, 0] = p[::-1, 0]
    r0, r1 = lateral_roughness(p), lateral_roughness(q)
    t0, t1 = total_turning(p), total_turning(q)
    f_rough = max(r0, _ROUGH_FLOOR) / max(r1, _ROUGH_FLOOR)
    f_turn = max(t0, _TURN_FLOOR) / max(t1, _TURN_FLOOR)
    exact = r1 <= _ROUGH_FLOOR and r0 >= PAIRING_EXACT_EXCESS
    found = f_rough >= PAIRING_FACTOR and f_turn >= PAIRING_FACTOR and (r0 - r1 >= PAIRING_MIN_EXCESS or exact)
    return bool(found), q, r0, r1, t0, t1


def _pairing(course: Course, st: _State, out: list[Defect], layer: LayerEvidence | None = None) -> None:
    p = st.points
    if len(p) < 3:
        return
    found, q, r0, r1, t0, t1 = _pairing_measures(p)
    evidence = layer.mirrored if layer is not None else ""
    if not found and not (evidence and columns_sorted(p)):
        return
    sorted_cols = columns_sorted(p)
    kind = DefectKind.COLUMNS_SORTED if sorted_cols else DefectKind.REVERSED_PAIRING
    # heights: with the y column (as read) or with the x column?
    certain, note = True, ""
    if float(np.ptp(p[:, 2])) > DUPLICATE_TOL:
        q_x = q.copy()
        q_x[:, 2] = p[::-1, 2]
        h_y, h_x = _height_roughness(q), _height_roughness(q_x)
        if h_x * PAIRING_FACTOR <= h_y:
            q = q_x
            note = "; heights taken with the x column"
        elif not h_y * PAIRING_FACTOR <= h_x:
            certain, note = False, "; the heights fit either column, so the repair is not certain"
    normals = st.normals
    if normals is not None and float(np.ptp(normals, axis=0).max()) > 1e-9:
        certain, note = False, note + "; the course's normals vary and cannot be re-paired with certainty"
    given, fixed = _ply_angle(_heading_deg(p)), _ply_angle(_heading_deg(q))
    err = abs(_ply_angle(given - fixed))
    what = (
        "x and y columns each sorted ascending on their own (x stored in reverse order relative to y)"
        if sorted_cols
        else "x column stored in reverse order relative to y (mirrored pairing)"
    )
    if found:
        msg = (
            f"{what}: re-paired as (x[n−1−i], y[i]) the course is smooth (3-point residual "
            f"{r0 * 1e3:.2f} → {r1 * 1e3:.3f} mm, turning {np.degrees(t0):.0f}° → {np.degrees(t1):.0f}°) and "
            f"runs at {fixed:+.0f}°; as given it would be laid at {given:+.0f}° (fibre-angle error "
            f"{err:.0f}°){note}"
        )
    else:  # the course alone is as smooth either way: its layer tells
        msg = (
            f"{what}, found in its layer: {evidence}; re-paired as (x[n−1−i], y[i]) the course runs at "
            f"{fixed:+.0f}°, as given it would be laid at {given:+.0f}° (fibre-angle error {err:.0f}°){note}"
        )
    figures = {
        "roughness_given": r0,
        "roughness_repaired": r1,
        "turning_given": t0,
        "turning_repaired": t1,
        "angle_given_deg": given,
        "angle_repaired_deg": fixed,
        "angle_error_deg": err,
        "found_in_layer": not found,
    }
    first = 0
    d = Defect(
        kind,
        course.layer,
        course.course,
        int(st.index[first]),
        int(st.lines[first]),
        course.source,
        msg,
        certain,
        True,
        figures=figures,
    )
    if certain and st.repairable:
        st.points = q
        d = _with_repair(d, st)
    else:
        st.repairable = False
    out.append(d)


def _with_repair(d: Defect, st: _State) -> Defect:
    for a in (st.points, st.lines):
        a.flags.writeable = False
    return Defect(**{**d.__dict__, "repaired": st.points, "repaired_lines": st.lines, "repaired_normals": st.normals})


def _duplicates(course: Course, st: _State, out: list[Defect]) -> None:
    p = st.points
    n = len(p)
    if n < 2:
        return
    step = row_norms(np.diff(p, axis=0))
    for kind, lo, hi in (
        (DefectKind.DUPLICATE, -1.0, DUPLICATE_TOL),
        (DefectKind.NEAR_DUPLICATE, DUPLICATE_TOL, NEAR_DUPLICATE_TOL),
    ):
        hits = np.flatnonzero((step >= lo) & (step < hi)) + 1  # the later waypoint of each pair
        if not hits.size:
            continue
        lines = [int(st.lines[i]) for i in hits]
        shown = ", ".join(str(x) for x in lines[:8]) + (" …" if len(lines) > 8 else "")
        if kind is DefectKind.DUPLICATE:
            msg = f"{len(hits)} waypoint(s) repeat the previous one (line {shown})"
        else:
            msg = (
                f"{len(hits)} waypoint(s) within {NEAR_DUPLICATE_TOL * 1e3:g} mm of the previous one "
                f"(closest {step[hits - 1].min() * 1e6:.1f} µm; line {shown})"
            )
        msg += "; the planner merges them, --repair drops them"
        out.append(
            Defect(
                kind,
                course.layer,
                course.course,
                int(st.index[hits[0]]),
                lines[0],
                course.source,
                msg,
                True,
                False,
                figures={"count": int(hits.size), "closest": float(step[hits - 1].min())},
            )
        )
    # the repair: drop every waypoint closer than NEAR_DUPLICATE_TOL to the previous kept one
    from .fitting import drop_duplicates

    if (step < NEAR_DUPLICATE_TOL).any() and st.repairable:
        kept = drop_duplicates(p, NEAR_DUPLICATE_TOL)
        st.points, st.lines, st.index = p[kept], st.lines[kept], st.index[kept]
        if st.normals is not None:
            st.normals = st.normals[kept]
        k = len(out) - 1  # the repair of both kinds: attach to the last one
        out[k] = _with_repair(out[k], st)


def _revisited(course: Course, st: _State, out: list[Defect]) -> None:
    p = st.points
    if len(p) < 4:
        return
    from scipy.spatial import cKDTree

    pairs = cKDTree(p).query_pairs(NEAR_DUPLICATE_TOL, output_type="ndarray")
    if not len(pairs):
        return
    pairs = pairs[np.abs(pairs[:, 1] - pairs[:, 0]) > 1]
    if not len(pairs):
        return
    i, j = sorted(pairs[np.argmin(pairs.min(axis=1))].tolist())
    out.append(
        Defect(
            DefectKind.REVISITED,
            course.layer,
            course.course,
            int(st.index[i]),
            int(st.lines[i]),
            course.source,
            f"waypoint on line {int(st.lines[j])} coincides with the one on line {int(st.lines[i])} "
            f"({j - i} waypoints earlier): the course comes back on itself ({len(pairs)} such pair(s))",
            False,
            True,
            figures={"pairs": int(len(pairs))},
        )
    )
    st.repairable = False


def _out_of_order(course: Course, st: _State, out: list[Defect]) -> None:
    from .fitting import chord_parameter, estimate_noise

    p = st.points
    d = np.diff(p[:, :2], axis=0)
    L = row_norms(d)
    # only steps long against the waypoint noise have a direction to turn back from (noise of
    # σ moves a waypoint by ~σ; the median-based estimate ignores a few rows out of order)
    q = _distinct(p, NEAR_DUPLICATE_TOL)
    sigma = estimate_noise(q, chord_parameter(q)) if len(q) >= 5 else 0.0
    ok = np.flatnonzero(L >= max(OUT_OF_ORDER_MIN_STEP, 6.0 * sigma))
    if len(ok) < 2:
        return
    u = d[ok] / L[ok, None]
    cos = np.sum(u[1:] * u[:-1], axis=1)
    back = np.flatnonzero(cos < np.cos(np.radians(REVERSAL_DEG)))
    if not back.size:
        return
    rows = ok[back + 1]  # the step that turns back starts at this waypoint
    lines = [int(st.lines[i]) for i in rows]
    shown = ", ".join(str(x) for x in lines[:8]) + (" …" if len(lines) > 8 else "")
    turn = float(np.degrees(np.arccos(np.clip(cos[back].min(), -1.0, 1.0))))
    out.append(
        Defect(
            DefectKind.OUT_OF_ORDER,
            course.layer,
            course.course,
            int(st.index[rows[0]]),
            lines[0],
            course.source,
            f"the course turns back on itself {back.size} time(s) (by up to {turn:.0f}°, at line {shown}): "
            "waypoints stored out of order",
            False,
            True,
            figures={"reversals": int(back.size), "max_turn_deg": turn},
        )
    )
    st.repairable = False


def _short(course: Course, st: _State, out: list[Defect], min_length: float) -> None:
    L = course_length(st.points)
    if L >= min_length:
        return
    out.append(
        Defect(
            DefectKind.SHORT_COURSE,
            course.layer,
            course.course,
            int(st.index[0]),
            int(st.lines[0]),
            course.source,
            f"the course is {L * 1e3:.2f} mm long ({len(st.points)} waypoints, lines {int(st.lines[0])}–"
            f"{int(st.lines[-1])}), shorter than process.min_course_length {min_length * 1e3:g} mm: "
            "not laid",
            False,
            True,
            figures={"length": L, "min_course_length": min_length},
        )
    )
    st.repairable = False


def _units(course: Course, st: _State, out: list[Defect]) -> bool:
    """A course whose coordinates cannot be metres (beyond :data:`MAX_COORDINATE`): True when found."""
    size = np.abs(st.points).max(axis=1)
    i = int(np.argmax(size))
    if not size[i] > MAX_COORDINATE:
        return False
    out.append(
        Defect(
            DefectKind.NOT_METRES,
            course.layer,
            course.course,
            int(st.index[i]),
            int(st.lines[i]),
            course.source,
            f"waypoint coordinates reach {size[i]:g} (line {int(st.lines[i])}), beyond the {MAX_COORDINATE:g} m "
            "of any robot cell: a laminate file is in metres, this one looks like millimetres (divide every "
            "value by 1000): not laid",
            False,
            True,
            figures={"max_coordinate": float(size[i])},
        )
    )
    st.repairable = False
    return True


def _normals_into_mold(course: Course, st: _State, out: list[Defect]) -> None:
    """Six-column courses whose normals point down, into the mold (the sign flipped on export)."""
    if st.normals is None:
        return
    nz = st.normals[:, 2]
    down = np.flatnonzero(nz < 0.0)
    if not down.size:
        return
    certain = bool(np.all(nz[down] < -NORMAL_FLIP_MIN))
    lines = [int(st.lines[i]) for i in down]
    shown = ", ".join(str(x) for x in lines[:8]) + (" …" if len(lines) > 8 else "")
    what = "every normal points" if down.size == len(nz) else f"{down.size} of {len(nz)} normals point"
    msg = (
        f"{what} down, into the mold (nz as low as {nz[down].min():.2f}; line {shown}): the "
        "roller would come from below"
        + ("; --repair flips them" if certain else "; some are near horizontal, so flipping is not certain")
    )
    d = Defect(
        DefectKind.NORMALS_INTO_MOLD,
        course.layer,
        course.course,
        int(st.index[down[0]]),
        lines[0],
        course.source,
        msg,
        certain,
        True,
        figures={"count": int(down.size), "min_nz": float(nz[down].min())},
    )
    if certain and st.repairable:
        n = st.normals.copy()
        n[down] *= -1.0
        n.flags.writeable = False
        st.normals = n
        d = _with_repair(d, st)
    else:
        st.repairable = False
    out.append(d)


def _normals_along_course(course: Course, st: _State, out: list[Defect]) -> None:
    """Six-column courses whose normals lie along the direction of travel: not a mold's normals
    (another column exported in their place, the tangent most likely)."""
    if st.normals is None or len(st.points) < 2:
        return
    p = st.points
    s = np.concatenate(([0.0], np.cumsum(row_norms(np.diff(p, axis=0)))))
    if s[-1] <= 0.0:
        return
    half = min(0.5 * NORMAL_ALONG_CHORD, 0.5 * s[-1])
    lo = np.clip(np.searchsorted(s, s - half, side="right") - 1, 0, len(p) - 1)
    hi = np.clip(np.searchsorted(s, s + half, side="left"), 0, len(p) - 1)
    d = p[hi] - p[lo]
    L = row_norms(d)
    n = st.normals / np.maximum(row_norms(st.normals), 1e-300)[:, None]
    ok = L > 0.0
    if not ok.any():
        return
    cos = np.abs(np.sum(n[ok] * d[ok], axis=1)) / L[ok]
    angle = float(np.degrees(np.arccos(np.clip(np.median(cos), 0.0, 1.0))))
    if angle >= NORMAL_ALONG_MAX_DEG:
        return
    out.append(
        Defect(
            DefectKind.NORMALS_ALONG_COURSE,
            course.layer,
            course.course,
            int(st.index[0]),
            int(st.lines[0]),
            course.source,
            f"the given normals lie along the course, not across it (median {angle:.0f}° from the direction of "
            f"travel; a mold normal is at 90° to every course on it): are columns 4–6 the course's tangent, or "
            "another quantity than the mold normal?",
            False,
            True,
            figures={"median_angle_deg": angle},
        )
    )
    st.repairable = False


def find_terraces(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Height steps of a course: ``(i, dz)`` for each riser between waypoints i and i+1.

    A riser rises or falls by ≥ :data:`TERRACE_STEP` more than the course's median slope
    predicts over that step, at a slope ≥ :data:`TERRACE_STEEPNESS` × the median slope (and
    ≥ 0.1) and ≥ :data:`TERRACE_STEEPNESS` × the slope around it — the steeper of its two sides,
    each side the gentler of its two steps: a riser stands out from the treads on both sides
    (however short: the shipped demoCurved's are one step), a ramp of the mold is as steep as
    the steps on at least one side of each of its steps. Args: points (N, 3), m. Returns index
    array and signed excess heights (m).
    """
    p = np.asarray(points, float)
    if len(p) < 2:
        return np.zeros(0, int), np.zeros(0)
    ds = row_norms(np.diff(p[:, :2], axis=0))
    dz = np.diff(p[:, 2])
    ok = ds > DUPLICATE_TOL
    if not ok.any():
        return np.zeros(0, int), np.zeros(0)
    slope = np.abs(dz[ok]) / ds[ok]
    med = float(np.median(slope))
    g = float(np.sum(dz[ok]) / np.sum(ds[ok]))  # mean signed slope
    excess = dz - g * ds
    steep = np.abs(dz) > np.maximum(TERRACE_STEEPNESS * med, 0.1) * np.maximum(ds, DUPLICATE_TOL)
    hit = np.flatnonzero((np.abs(excess) >= TERRACE_STEP) & steep)
    if len(hit):
        all_slope = np.where(ok, np.abs(dz) / np.maximum(ds, DUPLICATE_TOL), np.nan)
        pad = np.concatenate((np.full(2, np.nan), all_slope, np.full(2, np.nan)))
        with np.errstate(all="ignore"):  # (a course end: a side without steps)
            left = np.fmin(pad[hit], pad[hit + 1])  # steps k−2, k−1
            right = np.fmin(pad[hit + 3], pad[hit + 4])  # steps k+1, k+2
            local = np.nan_to_num(np.fmax(left, right), nan=0.0)
        hit = hit[np.abs(dz[hit]) > TERRACE_STEEPNESS * local * np.maximum(ds[hit], DUPLICATE_TOL)]
    return hit, excess[hit]


def _terraces(course: Course, st: _State, out: list[Defect]) -> None:
    hit, excess = find_terraces(st.points)
    if not hit.size:
        return
    lines = [int(st.lines[i + 1]) for i in hit]
    shown = ", ".join(str(x) for x in lines[:8]) + (" …" if len(lines) > 8 else "")
    out.append(
        Defect(
            DefectKind.HEIGHT_TERRACE,
            course.layer,
            course.course,
            int(st.index[hit[0] + 1]),
            lines[0],
            course.source,
            f"heights climb in {hit.size} step(s) of up to {np.abs(excess).max() * 1e3:.1f} mm over a "
            f"short distance (at line {shown}): terraces where the design mesh's lines are crossed, "
            "not the mold's shape",
            False,
            False,
            figures={"steps": int(hit.size), "max_step": float(np.abs(excess).max())},
        )
    )


def _in_layer(course: Course, st: _State, out: list[Defect], layer: LayerEvidence) -> None:
    copied = stacked = False
    for ov in layer.overlaps:
        if ov.stacked:
            if stacked or course.normals is not None:  # named once; six columns carry the normals
                continue
            stacked = True
            i = int(np.clip(ov.index, 0, len(course.lines) - 1))
            out.append(
                Defect(
                    DefectKind.STACKED_COURSES,
                    course.layer,
                    course.course,
                    i,
                    int(course.lines[i]),
                    course.source,
                    f"seen from above the course lies on course {ov.other} of the same layer over {ov.fraction:.0%} "
                    f"of its length, {ov.closest * 1e3:.0f} mm from it in space: the layer's mold is not one "
                    "surface seen from above (a vertical wall or an undercut), which three columns cannot describe "
                    "(a mold reconstructed from them would press the roller down); give the mold normals "
                    "(six columns: x y z nx ny nz)",
                    False,
                    True,
                    figures={"other_course": ov.other, "fraction": ov.fraction, "distance": ov.closest},
                )
            )
            st.repairable = False
            continue
        if ov.duplicate and copied:  # a copy of several: named once, after the first
            continue
        copied = copied or ov.duplicate
        i = int(np.clip(ov.index, 0, len(course.lines) - 1))
        line = int(course.lines[i])
        figures = {
            "other_course": ov.other,
            "length": ov.length,
            "fraction": ov.fraction,
            "closest": ov.closest,
            "xy": list(ov.xy),
        }
        where = f"({ov.xy[0] * 1e3:.1f}, {ov.xy[1] * 1e3:.1f}) mm"
        if ov.duplicate:
            out.append(
                Defect(
                    DefectKind.DUPLICATE_COURSE,
                    course.layer,
                    course.course,
                    i,
                    line,
                    course.source,
                    f"the course lies on course {ov.other} of the same layer over {ov.fraction:.0%} of its length "
                    f"(centerlines {ov.closest * 1e3:.2f} mm apart at the closest, {where}): its tow would be laid "
                    "on that one's in the same ply; not laid (if the two belong to different plies, give each ply "
                    "its own 'Layer N' header: the plies are then stacked)",
                    False,
                    True,
                    figures=figures,
                )
            )
            st.repairable = False
            continue
        how = (
            f"crosses course {ov.other} of the same layer at {where}"
            if ov.length < OVERLAP_CROSSING_LENGTH
            else f"lies on course {ov.other} of the same layer for {ov.length * 1e3:.0f} mm from about {where}"
        )
        out.append(
            Defect(
                DefectKind.COURSES_OVERLAP,
                course.layer,
                course.course,
                i,
                line,
                course.source,
                f"the course {how} (centerlines {ov.closest * 1e3:.2f} mm apart at the closest): the two tows "
                "lie on each other there",
                False,
                False,
                figures=figures,
            )
        )


def overlap_warnings(course: Course, layer: LayerEvidence | None) -> list[str]:
    """The planner's warnings for a laid course that crosses or lies on others of its layer."""
    if layer is None or not layer.overlaps:
        return []
    out: list[Defect] = []
    st = _State(course.points, course.lines, course.normals, np.arange(len(course.points)))
    _in_layer(
        course, st, out, LayerEvidence(overlaps=tuple(o for o in layer.overlaps if not (o.duplicate or o.stacked)))
    )
    return [f"{d.kind.value} (line {d.line}): {d.message}" for d in out]


def find_defects(
    course: Course, min_length: float = DEFAULT_MIN_COURSE_LENGTH, layer: LayerEvidence | None = None
) -> list[Defect]:
    """Every defect of ``course`` (as read from its file), in the order they are repaired.

    Args:
        course: waypoints as given (laminate frame of the file, before any placement yaw).
        min_length: ``process.min_course_length``, m.
        layer: what the other courses of its layer show about it
            (:func:`~layla_planner.layer_checks.layer_evidence`); None: the course alone.
    """
    st = _State(
        np.asarray(course.points, float).copy(),
        np.asarray(course.lines, np.int64).copy(),
        None if course.normals is None else np.asarray(course.normals, float).copy(),
        np.arange(len(course.points)),
    )
    out: list[Defect] = []
    if _units(course, st, out):  # the other measures (in metres) mean nothing then
        return out
    _normals_into_mold(course, st, out)
    _normals_along_course(course, st, out)
    _pairing(course, st, out, layer)
    _duplicates(course, st, out)
    _revisited(course, st, out)
    _out_of_order(course, st, out)
    _short(course, st, out, min_length)
    _terraces(course, st, out)
    if layer is not None:
        _in_layer(course, st, out, layer)
    return out


def repair_course(
    course: Course,
    defects: list[Defect] | None = None,
    min_length: float = DEFAULT_MIN_COURSE_LENGTH,
    layer: LayerEvidence | None = None,
) -> tuple[Course, list[Defect]]:
    """The course with its certain repairs applied, and the defects repaired.

    Repairs are applied only when every blocking defect of the course has a certain repair;
    otherwise the course is returned as given (and nothing is listed as repaired).
    """
    defects = find_defects(course, min_length, layer) if defects is None else defects
    if any(d.blocking and not d.certain for d in defects):
        return course, []
    done = [d for d in defects if d.certain and d.repaired is not None]
    if not done:
        return course, []
    last = done[-1]
    fixed = msgspec.structs.replace(
        course,
        points=last.repaired,
        lines=last.repaired_lines,
        normals=last.repaired_normals,
        line=int(last.repaired_lines[0]),
    )
    return fixed, [d for d in defects if d.certain]


def screen_course(
    course: Course,
    min_length: float = DEFAULT_MIN_COURSE_LENGTH,
    repair: bool = False,
    layer: LayerEvidence | None = None,
) -> tuple[Course, list[Defect]]:
    """The planner's gate: the course to plan and the repairs applied to it (``layer``: what its
    layer shows about it, :func:`~layla_planner.layer_checks.layer_evidence`; the overlaps it
    reports that do not stop the course are the caller's to warn about, :func:`overlap_warnings`).

    Raises:
        PlanningError: a blocking defect (reason ``export defect: <name>`` or ``course too short``);
            the message names the defect, file and line and says whether ``--repair`` would fix it.
    """
    defects = find_defects(course, min_length, layer)
    blocking = [d for d in defects if d.blocking]
    name = f"layer {course.layer} course {course.course}"
    if blocking:
        fixable = all(d.certain for d in blocking)
        if not (repair and fixable):
            d = blocking[0]
            reason = d.kind.value if d.kind is DefectKind.SHORT_COURSE else f"export defect: {d.kind.value}"
            hint = ""
            if d.kind is DefectKind.DUPLICATE_COURSE:
                hint = "; correct the export (remove one of the two)"
            elif d.kind is not DefectKind.SHORT_COURSE:
                hint = ("; " + REPAIR_HINT) if fixable else "; no certain repair: correct the export"
            others = "".join(f"; also {o.kind.value} (line {o.line})" for o in blocking[1:])
            kind = Failure.SHORT_COURSE if d.kind is DefectKind.SHORT_COURSE else Failure.EXPORT_DEFECT
            raise PlanningError(
                name, reason, detail=f"{d.message} (line {d.line} of {d.source}){others}{hint}", kind=kind
            )
    if not repair:
        return course, []
    return repair_course(course, defects, min_length, layer)
