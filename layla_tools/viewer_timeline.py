"""What ``layla view`` plays: course trajectories joined into one 4 ms timeline.

:func:`build_planned` plans courses of a laminate (the planner, the cell's configuration) and
:func:`build_record` reads a run directory of the daemon's records; both return a
:class:`Scenario` — the courses, a :class:`Timeline` of joints at every RSI tick (courses joined
by the daemon's jerk-limited transfers, from home and back), the course lines to draw and the
planned approach/retract paths. Nothing here draws or needs viser.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from layla_daemon.stream import PHASE_NAMES, TRANSFER
from .viewer_scene import TRAIL_OFF_COLOR, speed_colors

if TYPE_CHECKING:
    from layla_planner.laminate import LaminateIndex

TRAIL_STRIDE = 2
"""Trail samples every this many 4 ms ticks in playback."""
#: Phase codes and names of a :class:`Timeline`: the stream's (approach, deposit, retract,
#: then the transfers between courses).
PHASE_TEXT = PHASE_NAMES[: TRANSFER + 1]
SPEED_SCALE = 1.25
"""The trail's colour scale reaches this multiple of the requested laydown speed."""


class ViewerError(RuntimeError):
    """The viewer cannot start (missing package, bad run directory, …); message for people."""


# --------------------------------------------------------------------------------------------------
# what is played
# --------------------------------------------------------------------------------------------------
@dataclass
class CourseItem:
    """One course as the viewer shows it."""

    key: tuple
    """(source, layer, course)"""
    state: str
    """Its state once laid: done / interrupted (records), or planned / failed."""
    reason: str = ""
    start: int = -1
    """First tick in the :class:`Timeline` (-1: not in it, e.g. failed)."""
    end: int = -1
    """Last tick."""
    length: float = 0.0
    """Deposit length, m."""
    speed: float = 0.0
    """Planned laydown speed, m/s."""
    closest: tuple | None = None
    """The planner's closest approach (distance m, (body, body), arc length m) of the course
    (``TrajectoryInfo.min_distance``, ``closest_pair``, ``closest_s``), None if not reported."""

    @property
    def label(self) -> str:
        return f"L{self.key[1]} C{self.key[2]}"


@dataclass
class Timeline:
    """Joint motion at the RSI tick (rows) with what each tick belongs to."""

    dt: float
    q: np.ndarray
    """(n, 6) rad."""
    phase: np.ndarray
    """(n,) 0 approach, 1 deposit, 2 retract, 3 transfer."""
    laser: np.ndarray
    """(n,) power fraction (0: off)."""
    item: np.ndarray
    """(n,) index of the :class:`CourseItem`, -1 on transfers."""
    s: np.ndarray
    """(n,) arc length along the course, m (0 on transfers)."""
    tcp: np.ndarray = field(default=None)
    """(n, 3) TCP position in the robot base frame, m."""
    speed: np.ndarray = field(default=None)
    """(n,) TCP speed, m/s."""

    @property
    def n(self) -> int:
        return len(self.q)

    @property
    def duration(self) -> float:
        return max(self.n - 1, 0) * self.dt


class TimelineBuilder:
    """Concatenates courses with transfers between them."""

    def __init__(self, robot, cell, dt: float = 0.004) -> None:
        from layla_planner.transfer import transfer_limits

        self.robot, self.cell, self.dt = robot, cell, dt
        self.limits = transfer_limits(robot, cell.transfer)
        self.parts: list[tuple] = []
        self.n = 0
        self.q_last: np.ndarray | None = None

    def _append(self, q, phase, laser, item, s) -> None:
        self.parts.append(
            (
                np.asarray(q, float),
                np.asarray(phase, np.uint8),
                np.asarray(laser, float),
                np.full(len(q), item, np.int32),
                np.asarray(s, float),
            )
        )
        self.n += len(q)
        self.q_last = np.asarray(q[-1], float)

    def start(self, q: np.ndarray) -> None:
        self._append(np.asarray(q, float)[None], [TRANSFER], [0.0], -1, [0.0])

    def transfer_to(self, q1: np.ndarray) -> None:
        """Joint transfer from the last tick to ``q1`` (ruckig, the cell's transfer limits)."""
        from layla_planner.transfer import TransferError, plan_transfer

        q0 = self.q_last
        q1 = np.asarray(q1, float)
        if q0 is None:
            return self.start(q1)
        if np.abs(q1 - q0).max() < 1e-9:
            return None
        try:
            q = plan_transfer(q0, q1, self.limits, self.dt)
        except TransferError:  # the viewer shows it anyway: straight line at the speed limits
            k = max(1, int(np.ceil(np.max(np.abs(q1 - q0) / self.limits.vmax) / self.dt)))
            q = q0 + np.linspace(0, 1, k + 1)[1:, None] * (q1 - q0)
        self._append(q, np.full(len(q), TRANSFER), np.zeros(len(q)), -1, np.zeros(len(q)))
        return None

    def course(self, q, phase, laser, s, item: CourseItem, index: int) -> None:
        self.transfer_to(q[0])
        item.start = self.n
        self._append(q, phase, laser, index, s)
        item.end = self.n - 1

    def finish(self, tcp: np.ndarray, smooth: int = 1) -> Timeline:
        from layla_planner.kinematics import fk_tcp

        if not self.parts:
            self.start(self.cell.home())
        q, phase, laser, item, s = (np.concatenate(x) for x in zip(*self.parts))
        tl = Timeline(self.dt, q, phase, laser, item, s)
        pos = np.empty((tl.n, 3))
        for a in range(0, tl.n, 20000):  # chunks: joint_frames holds (K, 6, 4, 4)
            pos[a : a + 20000] = fk_tcp(self.robot, q[a : a + 20000], tcp)[:, :3, 3]
        tl.tcp = pos
        v = np.linalg.norm(np.gradient(pos, self.dt, axis=0), axis=1) if tl.n > 1 else np.zeros(tl.n)
        if smooth > 1 and tl.n > smooth:
            v = np.convolve(v, np.ones(smooth) / smooth, mode="same")
        tl.speed = v
        return tl


def trail_segments(tl: Timeline, v_scale: float, stride: int = TRAIL_STRIDE):
    """The TCP trail of a timeline: segments (m, 2, 3), colours (m, 2, 3) and the tick at which
    each segment is complete (m,) ascending. Transfers leave no trail; the laser-off parts are grey."""
    idx_all = []
    for i in np.unique(tl.item[tl.item >= 0]):
        ticks = np.flatnonzero(tl.item == i)
        a, b = ticks[0], ticks[-1]
        k = np.arange(a, b + 1, stride)
        if k[-1] != b:
            k = np.append(k, b)
        idx_all.append(k)
    if not idx_all:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8), np.zeros(0, int)
    seg_a, seg_b = [], []
    for k in idx_all:
        seg_a.append(k[:-1])
        seg_b.append(k[1:])
    ka, kb = np.concatenate(seg_a), np.concatenate(seg_b)
    order = np.argsort(kb, kind="stable")
    ka, kb = ka[order], kb[order]
    seg = np.stack((tl.tcp[ka], tl.tcp[kb]), axis=1)
    col = np.empty((len(ka), 2, 3), np.uint8)
    for j, k in enumerate((ka, kb)):
        c = speed_colors(tl.speed[k], v_scale)
        off = (tl.laser[ka] <= 0) | (tl.laser[kb] <= 0)
        c[off] = TRAIL_OFF_COLOR
        col[:, j] = c
    return seg, col, kb


def lam_points(base_T_lam: np.ndarray, p_base: np.ndarray) -> np.ndarray:
    """Points (N, 3) of the robot base frame in the laminate frame."""
    from layla_planner.transforms import apply, inverse

    return apply(inverse(base_T_lam), p_base)


def phase_paths(robot, tcp, base_T_lam, q, phase, step: int = 5):
    """Approach and retract TCP paths (laminate frame) of a course trajectory."""
    from layla_planner.kinematics import fk_tcp

    out: list[np.ndarray | None] = []
    for ph in (0, 2):
        k = np.flatnonzero(phase == ph)
        if len(k) < 2:
            out.append(None)
            continue
        sel = np.unique(np.append(k[::step], k[-1]))
        if ph == 0 and k[-1] + 1 < len(q):  # join the deposit
            sel = np.append(sel, k[-1] + 1)
        if ph == 2 and k[0] > 0:
            sel = np.insert(sel, 0, k[0] - 1)
        out.append(lam_points(base_T_lam, fk_tcp(robot, q[sel], tcp)[:, :3, 3]))
    return out[0], out[1]


# --- planned playback -----------------------------------------------------------------------------
@dataclass
class Scenario:
    """What a playback controller shows: the course items, the timeline and the layers drawn."""

    title: str
    items: list[CourseItem]
    timeline: Timeline
    courses: dict[tuple, np.ndarray]
    """Every course line to draw, (source, layer, course) → waypoints (laminate frame)."""
    paths: dict[tuple, tuple] = field(default_factory=dict)
    """(source, layer, course) → (approach, retract) TCP paths, laminate frame."""
    v_scale: float = 0.1
    notes: list[str] = field(default_factory=list)
    collision: object | None = None
    """The cell's collision model (:class:`layla_planner.collision.CollisionModel`) the courses
    were checked against; None: not known."""
    closest: list["ClosestPair"] = field(default_factory=list)
    """The closest pair of every course and transfer of the timeline, in time order."""

    def closest_at(self, k: int) -> "ClosestPair | None":
        """The closest pair of the course or transfer tick ``k`` belongs to."""
        for c in self.closest:
            if c.start <= k <= c.end:
                return c
        return None


@dataclass
class ClosestPair:
    """Where a course or a transfer of a timeline comes closest to a collision: the pair of
    bodies, the tick, their two closest points (robot base frame, m) and coal's distance (m)."""

    start: int
    end: int
    """Ticks of the course or transfer."""
    what: str
    """"L1 C3" or "transfer"."""
    tick: int
    pair: tuple[str, str]
    a: np.ndarray
    b: np.ndarray
    distance: float

    @property
    def text(self) -> str:
        return f"{self.what}: {self.pair[0]}–{self.pair[1]} {self.distance * 1e3:.1f} mm"


def closest_pairs(cm, tl: Timeline, items: list[CourseItem], extension: float) -> list[ClosestPair]:
    """The closest pair of each course and transfer of ``tl`` against the collision model ``cm``.

    A course with the planner's report (:attr:`CourseItem.closest`) takes its pair and the tick
    of its arc length; other courses (records) and the transfers are measured here with the
    planner's :func:`~layla_planner.collision.closest` (the head not against the mold
    where the roller is on it, :func:`~layla_planner.collision.contact_mask`). The two points
    come from :func:`~layla_planner.collision.closest_points` at that tick."""
    from layla_planner.collision import closest, closest_points, contact_mask

    runs: list[tuple[int, int, CourseItem | None]] = [(it.start, it.end, it) for it in items if it.start >= 0]
    off = np.flatnonzero(tl.item < 0)
    if len(off):  # the transfers: runs of ticks outside every course
        cut = np.flatnonzero(np.diff(off) > 1)
        for a, b in zip(np.r_[off[0], off[cut + 1]], np.r_[off[cut], off[-1]]):
            if b > a:
                runs.append((int(a), int(b), None))
    out = []
    for a, b, it in sorted(runs, key=lambda r: r[0]):
        sl = slice(a, b + 1)
        if it is not None and it.closest is not None:
            _, pair, s_closest = it.closest
            k = a + int(np.argmin(np.abs(tl.s[sl] - s_closest)))
        else:
            contact = None if it is None else contact_mask(tl.phase[sl], tl.s[sl], extension)
            _, j, i = closest(cm, tl.q[sl], contact)
            k, pair = a + i, cm.pair_of(j)
        try:
            pa, pb, dist = closest_points(cm, tl.q[k], tuple(pair))
        except KeyError:  # a report naming a body this model lacks (another cell file)
            continue
        out.append(ClosestPair(a, b, "transfer" if it is None else it.label, k, (pair[0], pair[1]), pa, pb, dist))
    return out


def layer_courses(index, layers) -> dict[tuple, np.ndarray]:
    """Waypoints of every course of ``layers`` in a laminate index: (source, layer, course) → (N, 3)."""
    out = {}
    for layer in layers:
        for c in index.courses(layer):
            course = index.read(layer, c)
            out[(index.source, layer, c)] = np.asarray(course.points, float)
    return out


def build_planned(
    cell,
    laminate: str | Path,
    layer: int | list[int] | None = None,
    courses: list[int] | None = None,
    speed: float | None = None,
    max_deviation: float | None = None,
) -> Scenario:
    """Plan the selected courses of ``laminate`` (all when no selection) and lay them in a timeline.

    Raises the planner's ``LaminateError`` for a bad file or an unknown layer/course; a course
    the planner rejects becomes a failed item with the reason.
    """
    from layla_planner.laminate import index_laminate
    from layla_planner.pathsearch import PlanningError
    from layla_planner.planner import PlanOptions, plan_course

    from layla_planner.collision import cell_collision_model
    from layla_planner.placement import MoldBox, course_as_laid, resolve_stacking

    from layla_planner.surface import SurfaceError, laminate_mold, mold_body

    robot = cell.robot_model()
    index = index_laminate(laminate)
    stacking = resolve_stacking(index, cell, "auto")
    try:  # on the mold `layla plan` and the daemon lay it on (the cell's mesh, else reconstructed)
        mold = laminate_mold(index, cell, stacking.mode, mesh=cell.mold.mesh)
    except SurfaceError as exc:
        raise ViewerError(str(exc)) from None
    # the model `layla plan` checks the laminate against: its mold box (or surface), table, obstacles
    cm = cell_collision_model(cell, MoldBox.from_index(index, cell, stacking=stacking), robot, surface=mold_body(mold))
    entries = index.select(layer, courses)
    layers = list(dict.fromkeys(e.layer for e in entries))
    lines = layer_courses(index, layers)
    options = PlanOptions(speed=speed, max_deviation=max_deviation, dt=cell.rsi.cycle_ms / 1000.0)
    tcp = cell.tcp_matrix()
    base_T_lam = cell.laminate_matrix()
    builder = TimelineBuilder(robot, cell, options.dt)
    builder.start(cell.home())
    items: list[CourseItem] = []
    paths = {}
    for e in entries:
        key = (index.source, e.layer, e.course)
        item = CourseItem(key, "planned")
        items.append(item)
        try:
            res = plan_course(
                course_as_laid(index, e.layer, e.course, cell, stacking=stacking),
                cell,
                robot,
                options,
                mold=mold,
                collision=cm,
            )
        except PlanningError as err:
            item.state, item.reason = "failed", str(err)
            continue
        tr = res.trajectory
        q, phase = tr.q_array(), tr.phase_array()
        item.length, item.speed = tr.info.length, tr.info.laydown_speed
        if tr.info.min_distance is not None and len(tr.info.closest_pair) == 2:
            item.closest = (tr.info.min_distance, tuple(tr.info.closest_pair), tr.info.closest_s)
        builder.course(q, phase, tr.laser_array(), tr.s_array(), item, len(items) - 1)
        paths[key] = phase_paths(robot, tcp, base_T_lam, q, phase)
    builder.transfer_to(cell.home())
    tl = builder.finish(tcp)
    v_req = speed if speed is not None else cell.process.laydown_speed
    ok = sum(i.state != "failed" for i in items)
    what = f"layer {layer}" if layer is not None else f"{len(layers)} layer{'s' if len(layers) != 1 else ''}"
    title = f"{Path(index.source).name}, {what}: {ok} of {len(items)} courses planned"
    closest = closest_pairs(cm, tl, items, cell.process.extension_length)
    return Scenario(title, items, tl, lines, paths, SPEED_SCALE * v_req, collision=cm, closest=closest)


# --- recorded replay ------------------------------------------------------------------------------
_RECORD = re.compile(r"L(-?\d+)_C(-?\d+)_job(\d+)\.csv\Z")


def find_run(path: str | Path) -> Path:
    """The run directory: ``path`` itself if it holds records, else its newest ``run-*`` subdirectory."""
    p = Path(path)
    if not p.is_dir():
        raise ViewerError(f"{p}: no such directory (expected a run directory of the daemon's records)")
    if any(_RECORD.match(f.name) for f in p.iterdir()):
        return p
    runs = sorted(
        (d for d in p.glob("run-*") if d.is_dir() and any(_RECORD.match(f.name) for f in d.iterdir())),
        key=lambda d: d.name,
    )
    if not runs:
        raise ViewerError(f"{p}: no course records (L<layer>_C<course>_job<id>.csv) here or in a run-* subdirectory")
    return runs[-1]


def read_record(path: Path) -> dict:
    """One course record: ``t``, ``phase`` (str), ``cmd`` and ``act`` (n, 6) rad."""
    from layla_daemon.records import read_course_csv

    need = ("t", "ipoc", "phase", *(f"cmd_a{i}" for i in range(1, 7)), *(f"act_a{i}" for i in range(1, 7)))
    try:
        c = read_course_csv(path, need)
    except ValueError as e:
        raise ViewerError(str(e)) from None
    return {
        "t": c["t"],
        "phase": c["phase"],
        "cmd": np.column_stack([c[f"cmd_a{i}"] for i in range(1, 7)]),
        "act": np.column_stack([c[f"act_a{i}"] for i in range(1, 7)]),
    }


def build_record(cell, run_dir: str | Path, laminate: str | Path | None = None) -> Scenario:
    """Replay of a run directory (actual joints), courses in the order they were laid.

    The course lines come from the laminate each record names (its JSON summary), else from
    ``laminate``, else from the deposit as recorded.
    """
    from layla_planner.laminate import LaminateError, index_laminate

    run = find_run(run_dir)
    robot = cell.robot_model()
    tcp = cell.tcp_matrix()
    base_T_lam = cell.laminate_matrix()
    recs = []
    for f in run.iterdir():
        m = _RECORD.match(f.name)
        if not m:
            continue
        meta = {}
        js = f.with_suffix(".json")
        if js.exists():
            try:
                meta = json.loads(js.read_text())
            except ValueError:
                meta = {}
        recs.append((meta.get("started", 0.0), int(m.group(3)), int(m.group(1)), int(m.group(2)), f, meta))
    recs.sort(key=lambda r: (r[0], r[1]))
    dt = cell.rsi.cycle_ms / 1000.0
    builder = TimelineBuilder(robot, cell, dt)
    items: list[CourseItem] = []
    lines: dict[tuple, np.ndarray] = {}
    notes = []
    indexes: dict[str, LaminateIndex | None] = {}
    phase_code = {"approach": 0, "deposit": 1, "retract": 2}
    v_max = 0.0
    for _, job, layer, course, f, meta in recs:
        rec = read_record(f)
        if len(rec["t"]) == 0:
            continue
        index = None
        for source in (meta.get("source") or None, None if laminate is None else str(laminate)):
            if source is None:
                continue
            if source not in indexes:
                try:
                    indexes[source] = index_laminate(source)
                except (LaminateError, OSError) as e:
                    indexes[source] = None
                    notes.append(f"laminate {source} not readable here ({e})")
            index = indexes[source]
            if index is not None:
                break
        src = index.source if index is not None else (meta.get("source") or run.name)
        key = (src, layer, course)
        item = CourseItem(
            key,
            meta.get("outcome", "done") or "done",
            meta.get("reason", ""),
            speed=float(meta.get("planned_speed", 0.0)),
        )
        v_max = max(v_max, item.speed)
        items.append(item)
        ph = np.array([phase_code.get(p, TRANSFER) for p in rec["phase"]], np.uint8)
        q = rec["act"]
        builder.course(q, ph, (ph == 1).astype(float), np.zeros(len(q)), item, len(items) - 1)
        if index is not None:
            try:
                for k, pts in layer_courses(index, [layer]).items():
                    lines.setdefault(k, pts)
            except LaminateError as e:
                notes.append(str(e))
        if key not in lines:  # no laminate: the deposit as laid
            dep = np.flatnonzero(ph == 1)
            if len(dep) > 1:
                from layla_planner.kinematics import fk_tcp

                sel = np.unique(np.append(dep[::5], dep[-1]))
                lines[key] = lam_points(base_T_lam, fk_tcp(robot, q[sel], tcp)[:, :3, 3])
    builder.transfer_to(cell.home())
    tl = builder.finish(tcp, smooth=5)
    # arc length along each course as laid (0 where the deposit starts), its approach/retract
    paths = {}
    for item in items:
        if item.start < 0:
            continue
        sl = slice(item.start, item.end + 1)
        step = np.linalg.norm(np.diff(tl.tcp[sl], axis=0), axis=1)
        s = np.concatenate(([0.0], np.cumsum(step)))
        dep = np.flatnonzero(tl.phase[sl] == 1)
        if len(dep):
            s -= s[dep[0]]
            item.length = float(s[dep[-1]])
        tl.s[sl] = s
        paths[item.key] = phase_paths(robot, tcp, base_T_lam, tl.q[sl], tl.phase[sl])
    title = f"replay of {run}: {len(items)} course record{'s' if len(items) != 1 else ''}"
    cm = cell_model(cell, next((i for i in indexes.values() if i is not None), None), robot)
    return Scenario(
        title,
        items,
        tl,
        lines,
        paths,
        SPEED_SCALE * (v_max or cell.process.laydown_speed),
        notes,
        collision=cm,
        closest=closest_pairs(cm, tl, items, cell.process.extension_length),
    )


def cell_model(cell, index=None, robot=None):
    """The cell's collision model with the mold box of a laminate ``index`` (None: no mold, the
    table round the laminate frame's origin), as the daemon checks a job of it (no surface)."""
    from layla_planner.collision import cell_collision_model
    from layla_planner.placement import MoldBox

    box = None if index is None else MoldBox.from_index(index, cell)
    return cell_collision_model(cell, box, robot or cell.robot_model())
