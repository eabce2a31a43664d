"""What the robot did: per-tick recording on the reply path, CSV + JSON summary per course.

The reply path writes one row per packet into preallocated arrays (:class:`TickRecorder`: no
allocation per tick); when a course ends, :func:`write_course_record` (run in a worker thread)
writes ``L{layer}_C{course}_job{id}.csv`` with
``t,ipoc,phase,cmd_a1..cmd_a6,act_a1..act_a6,latency_us`` (joints in rad, full precision) and a
JSON summary next to it.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import msgspec
import numpy as np

from layla_planner.cell import ToleranceConfig
from layla_planner.kinematics import fk
from layla_planner.robot import RobotModel
from layla_planner.verify import polyline_distance

from .estimator import smooth_record, tcp_speeds
from .stream import DEPOSIT, PHASE_NAMES

CSV_HEADER = (
    "t,ipoc,phase,"
    + ",".join(f"cmd_a{i}" for i in range(1, 7))
    + ","
    + ",".join(f"act_a{i}" for i in range(1, 7))
    + ",latency_us,delay,s,laser"
)


def record_paths(directory: Path, layer: int, course: int, job_id: int) -> tuple[Path, Path]:
    """The CSV and JSON of a course record: ``L{layer}_C{course}_job{id}.csv|.json``."""
    stem = f"L{layer}_C{course}_job{job_id}"
    return Path(directory) / f"{stem}.csv", Path(directory) / f"{stem}.json"


def read_course_csv(csv_path: str | Path, need: tuple[str, ...] = ("t", "ipoc", "phase")) -> dict[str, np.ndarray]:
    """The one reader of a course record CSV (:func:`append_record_rows` writes it): every
    column by name — ``phase`` as strings, ``ipoc`` and ``delay`` as int64, the rest float
    (joints rad, ``t`` and ``s`` SI). Columns of older records that are missing are absent.
    Raises ValueError naming the file when a column of ``need`` is missing or a row is malformed."""
    csv_path = Path(csv_path)
    with open(csv_path) as f:
        head = f.readline().strip().split(",")
        rows = [line.rstrip("\n").split(",") for line in f if line.strip()]
    missing = [c for c in need if c not in head]
    if missing:
        raise ValueError(f"{csv_path}: not a LayLa course record (no column {', '.join(missing)})")
    out: dict[str, np.ndarray] = {}
    for i, name in enumerate(head):
        try:
            vals = [r[i] for r in rows]
            out[name] = (
                np.array(vals, dtype=str)
                if name == "phase"
                else np.array(vals, dtype=np.float64).astype(np.int64)
                if name in ("ipoc", "delay")
                else np.array(vals, dtype=np.float64)
            )
        except (IndexError, ValueError) as e:
            raise ValueError(f"{csv_path}: malformed row in column {name!r}: {e}") from None
    return out


def append_record_rows(csv_path: Path, rows: dict[str, np.ndarray], t0_ipoc: int, header: bool) -> int:
    """Append recorded rows to a course CSV (with the header first when ``header``), flushed
    to the OS and fsync'ed so that a daemon killed right after loses none of them; returns
    the number of rows written. Raises OSError (read-only, disk full) for the caller to fault."""
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    ipoc = rows["ipoc"]
    t = (ipoc - t0_ipoc) / 1000.0
    zero = np.zeros(len(ipoc))
    cols = np.column_stack(
        (
            t,
            rows["cmd"],
            rows["act"],
            rows["lat"] / 1e3,
            rows.get("delay", zero),
            rows.get("s", zero),
            rows.get("laser", zero),
        )
    ).tolist()  # Python floats: repr is exact
    names = [PHASE_NAMES[p] for p in rows["phase"].tolist()]
    with open(csv_path, "a" if not header else "w") as f:
        if header:
            f.write(CSV_HEADER + "\n")
        f.write(
            "".join(
                f"{r[0]!r},{ip},{ph}," + ",".join(map(repr, r[1:13])) + f",{r[13]!r},{int(r[14])},{r[15]!r},{r[16]!r}\n"
                for r, ip, ph in zip(cols, ipoc.tolist(), names)
            )
        )
        f.flush()
        os.fsync(f.fileno())
    return len(ipoc)


class TickRecorder:
    """Growable columns of per-tick data, filled by the reply path."""

    ipoc: np.ndarray
    phase: np.ndarray
    seg: np.ndarray
    idx: np.ndarray
    act: np.ndarray
    cmd: np.ndarray
    lat: np.ndarray
    s: np.ndarray
    delay: np.ndarray
    laser: np.ndarray

    def __init__(self, capacity: int = 1 << 14):
        self.n = 0
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        old = getattr(self, "ipoc", None)
        ipoc = np.zeros(cap, np.int64)
        phase = np.zeros(cap, np.uint8)
        seg = np.zeros(cap, np.int64)
        idx = np.zeros(cap, np.int64)
        act = np.zeros((cap, 6))
        cmd = np.zeros((cap, 6))
        lat = np.zeros(cap, np.int64)
        s = np.zeros(cap)
        delay = np.zeros(cap, np.int32)
        laser = np.zeros(cap)
        if old is not None:
            n = self.n
            ipoc[:n], phase[:n], seg[:n], idx[:n] = self.ipoc[:n], self.phase[:n], self.seg[:n], self.idx[:n]
            act[:n], cmd[:n], lat[:n], s[:n], delay[:n] = (
                self.act[:n],
                self.cmd[:n],
                self.lat[:n],
                self.s[:n],
                self.delay[:n],
            )
            laser[:n] = self.laser[:n]
        self.ipoc, self.phase, self.seg, self.idx = ipoc, phase, seg, idx
        self.act, self.cmd, self.lat, self.s, self.delay, self.laser = act, cmd, lat, s, delay, laser

    def add(
        self,
        ipoc: int,
        act,
        cmd,
        phase: int,
        seg_id: int,
        index: int,
        s: float,
        latency_ns: int,
        delay: int,
        laser: float = 0.0,
    ) -> None:
        n = self.n
        if n >= len(self.ipoc):
            self._alloc(2 * len(self.ipoc))
        self.ipoc[n] = ipoc
        self.act[n] = act
        self.cmd[n] = cmd
        self.phase[n] = phase
        self.seg[n] = seg_id
        self.idx[n] = index
        self.s[n] = s
        self.lat[n] = latency_ns
        self.delay[n] = delay
        self.laser[n] = laser
        self.n = n + 1

    def rows(self, start: int, stop: int | None = None) -> dict[str, np.ndarray]:
        """Copies of the columns of rows [start, stop); ``act`` converted to rad (it is stored
        as the robot sent it, in degrees)."""
        stop = self.n if stop is None else stop
        out = {
            k: getattr(self, k)[start:stop].copy()
            for k in ("ipoc", "cmd", "phase", "seg", "idx", "s", "lat", "delay", "laser")
        }
        out["act"] = np.radians(self.act[start:stop])
        return out

    def trim(self, keep_from: int) -> int:
        """Drop rows before ``keep_from`` (between courses); returns how many were dropped."""
        n = self.n - keep_from
        for k in ("ipoc", "act", "cmd", "phase", "seg", "idx", "s", "lat", "delay", "laser"):
            a = getattr(self, k)
            a[:n] = a[keep_from : self.n]
        self.n = n
        return keep_from


class CourseSummary(msgspec.Struct, kw_only=True):
    """The JSON summary of one executed course."""

    job_id: int
    source: str
    layer: int
    course: int
    reversed: bool | None = None
    """Laid against the order of the file's waypoints (None: a record from before it was kept)."""
    cell: str = ""
    """The cell (its name) the course was laid in."""
    cycle_ms: int = 4
    """The RSI cycle of the record's rows, ms."""
    trajectory_digest: str = ""
    """SHA-256 of the planned joint samples streamed (the queue keeps the trajectory itself)."""
    outcome: str
    """done | deviated (laid completely, outside a tolerance: see ``deviations``) | interrupted | failed"""
    deviations: list[str] = []
    """What was outside the cell's tolerances, and where (empty when done)."""
    reason: str = ""
    started: float
    finished: float
    ticks: int
    deposit_ticks: int
    planned_speed: float
    """Planned laydown speed, m/s."""
    measured_speed_mean: float
    """Mean TCP speed on the deposit from the smoothed feedback (Kalman RTS), m/s."""
    measured_speed_min: float
    measured_speed_max: float
    speed_error_max: float
    """max |measured − planned| on the deposit, m/s (excluding the filter's edge ticks)."""
    tracking_error_max: float
    """max |commanded − actual| over joints, rad (includes the servo delay)."""
    tcp_tracking_error_max: float
    """max distance between commanded and actual TCP, m (includes the servo delay)."""
    speed_in_tolerance: float = 0.0
    """Share of the deposit ticks whose measured speed is within the tolerance (0 … 1)."""
    path_error_max: float = 0.0
    """max distance of the actual TCP from the commanded path on the deposit, m (lag-free)."""
    robot_late: int = 0
    """Cycles the robot counted late during the course (rises of its Delay)."""
    normals_source: str = ""
    """Where the roller's normals came from when the course was planned: ``mesh``,
    ``reconstructed`` (the mold fitted to the laminate's waypoints), ``flat`` or ``file``
    (six-column waypoints) (:attr:`layla_planner.trajectory.TrajectoryInfo.normals_source`)."""
    repairs: list[str] = []
    """Export defects the planner repaired (``--repair``), each with its file line."""
    repair: bool = False
    """Planned with ``--repair`` (the mold of the file was fitted to the repaired courses too)."""
    interrupted_at_s: float | None = None
    """Arc length of the last commanded sample when the course was interrupted, m."""
    late_replies: int
    ipoc_gaps: int
    max_delay: int
    latency_p50_us: float
    latency_p99_us: float
    latency_p999_us: float
    latency_max_us: float
    csv: str


def summarise_latency(lat_ns: np.ndarray) -> dict[str, float]:
    if lat_ns.size == 0:
        return {"latency_p50_us": 0.0, "latency_p99_us": 0.0, "latency_p999_us": 0.0, "latency_max_us": 0.0}
    us = lat_ns / 1e3
    p = np.percentile(us, [50, 99, 99.9])
    return {
        "latency_p50_us": float(p[0]),
        "latency_p99_us": float(p[1]),
        "latency_p999_us": float(p[2]),
        "latency_max_us": float(us.max()),
    }


def write_course_record(
    directory: Path,
    rows: dict[str, np.ndarray],
    *,
    job_id: int,
    source: str,
    layer: int,
    course: int,
    outcome: str,
    reason: str,
    started: float,
    finished: float,
    planned_speed: float,
    robot: RobotModel,
    tcp: np.ndarray,
    cycle_ms: int = 4,
    interrupted_at_s: float | None = None,
    tolerance: ToleranceConfig | None = None,
    written: int = 0,
    normals_source: str = "",
    repairs: list[str] | None = None,
    reversed: bool | None = None,
    cell: str = "",
    trajectory_digest: str = "",
    repair: bool = False,
) -> CourseSummary:
    """Write the CSV and JSON of one course from its recorded rows; returns the summary.

    A course laid completely (``outcome`` "done") is judged against ``tolerance``: its
    outcome becomes "deviated" when the measured speed or the path error is outside it, with
    each deviation named (what, how much, where along the course) in ``deviations``.
    ``written``: rows already in the CSV (appended while the course ran); the rest are added."""
    directory.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = record_paths(directory, layer, course, job_id)
    n = len(rows["ipoc"])
    dt = cycle_ms / 1000.0
    ipoc = rows["ipoc"]
    if n > written or not written:
        append_record_rows(
            csv_path, {k: v[written:] for k, v in rows.items()}, int(ipoc[0]) if n else 0, header=not written
        )
    dep = rows["phase"] == DEPOSIT
    meas = np.zeros(0)
    if n >= 8:
        qs, qds, _ = smooth_record(rows["act"], dt, robot)
        speed = tcp_speeds(robot, qs, qds, tcp)
        edge = np.zeros(n, bool)
        edge[5:-5] = True
        meas = speed[dep & edge]
    tc = (fk(robot, rows["cmd"]) @ tcp)[:, :3, 3] if n else np.zeros((0, 3))
    ta = (fk(robot, rows["act"]) @ tcp)[:, :3, 3] if n else np.zeros((0, 3))
    gaps = np.diff(ipoc) if n > 1 else np.zeros(0, np.int64)
    tol = tolerance or ToleranceConfig()
    # late cycles as the robot counted them between our rows: its Delay (late cycles in a row),
    # at most the cycles since the previous row (the rule of RsiEndpoint.datagram_received)
    robot_late = int(np.sum(np.minimum(rows["delay"][1:].astype(np.int64), gaps // cycle_ms))) if n > 1 else 0
    deviations, share, path_err = judge(
        rows,
        meas,
        speed_index=np.flatnonzero(dep & edge) if n >= 8 else None,
        planned_speed=planned_speed,
        tc=tc,
        ta=ta,
        tol=tol,
    )
    if outcome == "done" and n and not dep.any():
        deviations.append("no deposit ticks were streamed")
    if outcome == "done" and deviations:
        outcome = "deviated"
    summary = CourseSummary(
        job_id=job_id,
        source=source,
        layer=layer,
        course=course,
        outcome=outcome,
        reason=reason,
        reversed=reversed,
        cell=cell,
        cycle_ms=cycle_ms,
        trajectory_digest=trajectory_digest,
        repair=repair,
        deviations=deviations,
        normals_source=normals_source,
        repairs=list(repairs or []),
        speed_in_tolerance=share,
        path_error_max=path_err,
        robot_late=robot_late,
        started=started,
        finished=finished,
        ticks=n,
        deposit_ticks=int(dep.sum()),
        planned_speed=planned_speed,
        measured_speed_mean=float(meas.mean()) if meas.size else 0.0,
        measured_speed_min=float(meas.min()) if meas.size else 0.0,
        measured_speed_max=float(meas.max()) if meas.size else 0.0,
        speed_error_max=float(np.abs(meas - planned_speed).max()) if meas.size else 0.0,
        tracking_error_max=float(np.abs(rows["cmd"] - rows["act"]).max()) if n else 0.0,
        tcp_tracking_error_max=float(np.linalg.norm(tc - ta, axis=1).max()) if n else 0.0,
        interrupted_at_s=interrupted_at_s,
        late_replies=int(np.sum(rows["lat"] > cycle_ms * 1_000_000)),
        ipoc_gaps=int(np.sum(gaps > cycle_ms)),
        max_delay=int(rows["delay"].max()) if n else 0,
        csv=str(csv_path),
        **summarise_latency(rows["lat"]),
    )
    json_path.write_text(json.dumps(msgspec.to_builtins(summary), indent=2))
    return summary


def where_the_record_ends(csv_path: Path, tail_bytes: int = 64_000) -> float | None:
    """Arc length (m) where the robot was at the last row of a (possibly partial) course CSV —
    that of the commanded sample nearest its last reported actual position (as
    :func:`layla_daemon.executor.s_reached`); None when the file has no usable rows. Reads only
    the file's end (bounded), so a long record costs nothing."""
    try:
        with open(csv_path, "rb") as f:
            head = f.readline().decode().strip().split(",")
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(size - tail_bytes, 0))
            lines = f.read().decode(errors="replace").splitlines()[1:]
    except OSError:
        return None
    col = {c: i for i, c in enumerate(head)}
    need = [f"cmd_a{i}" for i in range(1, 7)] + [f"act_a{i}" for i in range(1, 7)] + ["s"]
    if any(c not in col for c in need):
        return None
    rows = []
    for line in lines:
        parts = line.split(",")
        try:
            rows.append([float(parts[col[c]]) for c in need])
        except (IndexError, ValueError):
            continue  # the last line may be cut short by the kill
    if not rows:
        return None
    a = np.asarray(rows)
    d = np.abs(a[:, :6] - a[-1, 6:12]).max(axis=1)
    return float(a[int(np.argmin(d)), 12])


def judge(
    rows: dict[str, np.ndarray],
    meas: np.ndarray,
    *,
    speed_index: np.ndarray | None,
    planned_speed: float,
    tc: np.ndarray,
    ta: np.ndarray,
    tol: ToleranceConfig,
) -> tuple[list[str], float, float]:
    """Deviations of a laid course from the tolerances: ``(messages, share of deposit ticks with
    the speed in tolerance, path error max (m))``. ``meas`` is the measured TCP speed (m/s) at
    the rows ``speed_index``; ``tc``/``ta`` commanded and actual TCP positions (n, 3), m."""
    out: list[str] = []
    dep = rows["phase"] == DEPOSIT
    share, path_err = 0.0, 0.0
    if meas.size and planned_speed > 0:
        ok = np.abs(meas - planned_speed) <= tol.speed_rel * planned_speed
        share = float(ok.mean())
        if share < tol.speed_share:
            bad = speed_index[~ok]
            s_bad = rows["s"][bad] * 1e3
            worst = int(np.argmax(np.abs(meas - planned_speed)))
            out.append(
                f"laydown speed within ±{100 * tol.speed_rel:g} % on {100 * share:.1f} % of the deposit "
                f"(tolerance {100 * tol.speed_share:g} %): off between {s_bad.min():.1f} and "
                f"{s_bad.max():.1f} mm, worst {meas[worst] * 1e3:.1f} mm/s (planned "
                f"{planned_speed * 1e3:.1f}) at {rows['s'][speed_index[worst]] * 1e3:.1f} mm"
            )
    if dep.sum() >= 2:
        d = polyline_distance(ta[dep], tc)  # against the whole commanded path: the servo lag slides along it
        path_err = float(d.max())
        if path_err > tol.path_error:
            k = np.flatnonzero(dep)[int(np.argmax(d))]
            out.append(
                f"path error {path_err * 1e3:.2f} mm (tolerance {tol.path_error * 1e3:g} mm) at "
                f"{rows['s'][k] * 1e3:.1f} mm"
            )
    return out, share, path_err


def write_course_record_by_name(
    directory: Path, rows: dict[str, np.ndarray], *, robot_name: str, acc_max, jerk_max, **kw
) -> CourseSummary:
    """:func:`write_course_record` for a worker process: the robot model is loaded there by name
    (the daemon writes records in a separate process, so the Kalman smoother's Python loops
    never compete with the reply path for the GIL)."""
    from layla_planner.robot import load_robot

    return write_course_record(directory, rows, robot=load_robot(robot_name, acc_max, jerk_max), **kw)


def run_directory(root: str | Path) -> Path:
    """A new directory for this daemon run's records: ``<root>/run-YYYYmmdd-HHMMSS``."""
    d = Path(root) / time.strftime("run-%Y%m%d-%H%M%S")
    d.mkdir(parents=True, exist_ok=True)
    return d
