"""The planned trajectory of one course: the planner's output and the daemon's input.

One row per RSI tick (``dt`` = 4 ms): joint values (controller axis values, rad), the phase
(approach / deposit / retract), the arc length along the course and the laser power fraction.
:class:`Trajectory` is a msgspec Struct whose arrays travel as raw little-endian bytes, so a
course of thousands of ticks encodes to a compact msgpack message for Zenoh.
"""

from __future__ import annotations

import csv
from pathlib import Path

import msgspec
import numpy as np

#: Phase codes used in :attr:`Trajectory.phase`.
PHASES = ("approach", "deposit", "retract")
APPROACH, DEPOSIT, RETRACT = 0, 1, 2

CSV_HEADER = ("t", "phase", "a1", "a2", "a3", "a4", "a5", "a6", "laser")


class TrajectoryInfo(msgspec.Struct, kw_only=True):
    """Figures that describe how a course was planned (reported to people, recorded)."""

    length: float = 0.0
    """Deposit length (m)."""
    duration: float = 0.0
    """Total duration (s)."""
    requested_speed: float = 0.0
    """Requested laydown speed (m/s)."""
    laydown_speed: float = 0.0
    """Achieved constant laydown speed (m/s)."""
    speed_limited_by: str = ""
    """Why the requested speed was reduced: e.g. 'A4 velocity' ('' when it was not)."""
    fit_max_dev: float = 0.0
    """Max deviation of the fitted course from the waypoints (m)."""
    fit_mean_dev: float = 0.0
    """Mean deviation (m)."""
    peak_vel_pct: list[float] = msgspec.field(default_factory=list)
    """Per-joint peak |velocity| as % of its limit."""
    peak_acc_pct: list[float] = msgspec.field(default_factory=list)
    peak_jerk_pct: list[float] = msgspec.field(default_factory=list)
    limiting_joint: str = ""
    """The joint with the highest peak usage of any limit."""
    branch: str = ""
    """Inverse kinematics branch (shoulder/elbow/wrist configuration)."""
    planning_time: float = 0.0
    """Wall-clock planning time, s."""
    normals_source: str = ""
    """Where the roller's normals came from: 'mesh', 'reconstructed', 'flat' or 'file'."""
    height_correction: float = 0.0
    """Largest distance of a waypoint from the mold surface the course was laid on, m (height
    terraces of the design export removed)."""
    lift_clearance: float = 0.0
    """Smallest TCP height above the mold at the ends of the approach and retract, m."""
    lift_beyond_data: float = 0.0
    """How far the approach or retract runs beyond the area the mold surface was fitted to
    (waypoints or mesh; for six-column courses the mold reconstructed from the file), m; there
    ``lift_clearance`` is measured on the fit's linear continuation, not on the mold, and the
    tool rises by ``lift_allowance`` more (a mesh that reaches further checks it)."""
    lift_allowance: float = 0.0
    """How much higher the tool ends its approach or lift for running beyond that area, m (the
    larger end): :func:`layla_planner.geometry.unknown_allowance`, an allowance for a mold that
    bends up there; 0 when the lifts stay where the mold is known."""
    edge_tilt: float = 0.0
    """On a reconstructed surface, a course starting or ending at the edge of the waypoints: how
    far (rad) the roller may tilt off the mold within 20 mm of that end, where the surface is
    fitted from one side only (:func:`layla_planner.planner.edge_tilt`; counted in the plan
    report's Normals: line when above 1°); 0 otherwise."""
    roller_sink: float | None = None
    """On a curved mold: how deep the roller would be in the mold anywhere but on its contact
    patch, m (≤ 0: clear; :mod:`layla_planner.roller`); a warning says where when it is deeper than
    ``process.roller_compliance``. None: a flat mold (nothing to check)."""
    min_distance: float | None = None
    """Smallest distance between two checked collision bodies over every 4 ms sample, m (a
    lower bound where it is beyond 0.1 m; the head–mold pairs not counted where the roller is on
    the mold); None: not checked."""
    closest_pair: list[str] = msgspec.field(default_factory=list)
    """The two bodies at ``min_distance`` (e.g. ``["head", "table"]``)."""
    closest_s: float | None = None
    """Arc length where they are closest, m."""
    warnings: list[str] = msgspec.field(default_factory=list)
    repairs: list[str] = msgspec.field(default_factory=list)
    """Export defects repaired before planning (``PlanOptions.repair``), one message each."""


class Trajectory(msgspec.Struct, kw_only=True):
    """A time-parameterised joint trajectory of one course, sampled at every RSI tick.

    Arrays are stored as little-endian bytes; use the ``q_array``-style accessors.
    """

    version: int = 1
    robot: str = ""
    cell: str = ""
    source: str = ""
    """Laminate file name the course came from."""
    layer: int = 0
    course: int = 0
    reversed: bool = False
    dt: float = 0.004
    n: int = 0
    q: bytes = b""
    """(n, 6) float64: joint values, rad."""
    phase: bytes = b""
    """(n,) uint8: 0 approach, 1 deposit, 2 retract."""
    s: bytes = b""
    """(n,) float64: arc length along the fitted curve, m, 0 where the deposit starts."""
    laser: bytes = b""
    """(n,) float64: laser power as a fraction of nominal, in [0, 1]."""
    info: TrajectoryInfo = msgspec.field(default_factory=TrajectoryInfo)

    # --- construction / access -----------------------------------------------------------
    @classmethod
    def from_arrays(
        cls, q: np.ndarray, phase: np.ndarray, s: np.ndarray, laser: np.ndarray, dt: float = 0.004, **meta
    ) -> "Trajectory":
        q = np.ascontiguousarray(q, dtype="<f8")
        n = q.shape[0]
        if q.shape != (n, 6):
            raise ValueError(f"q must be (n, 6), got {q.shape}")
        return cls(
            n=n,
            dt=dt,
            q=q.tobytes(),
            phase=np.ascontiguousarray(phase, dtype="u1").tobytes(),
            s=np.ascontiguousarray(s, dtype="<f8").tobytes(),
            laser=np.ascontiguousarray(laser, dtype="<f8").tobytes(),
            **meta,
        )

    def q_array(self) -> np.ndarray:
        return np.frombuffer(self.q, dtype="<f8").reshape(self.n, 6)

    def phase_array(self) -> np.ndarray:
        return np.frombuffer(self.phase, dtype="u1")

    def s_array(self) -> np.ndarray:
        return np.frombuffer(self.s, dtype="<f8")

    def laser_array(self) -> np.ndarray:
        return np.frombuffer(self.laser, dtype="<f8")

    def t_array(self) -> np.ndarray:
        return np.arange(self.n) * self.dt

    @property
    def key(self) -> str:
        return f"L{self.layer}_C{self.course}"


_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(Trajectory)


def encode(traj: Trajectory) -> bytes:
    """Compact msgpack bytes of a trajectory (the wire format on Zenoh)."""
    return _encoder.encode(traj)


def decode(data: bytes) -> Trajectory:
    """Inverse of :func:`encode`; raises ``msgspec.ValidationError`` on malformed input."""
    return _decoder.decode(data)


_json = msgspec.json.Encoder()
#: The phase names as raw JSON text (no quotes), for :func:`to_csv_bytes`.
_PHASE_RAW = [msgspec.Raw(name.encode()) for name in PHASES]


def to_csv_bytes(traj: Trajectory) -> bytes:
    """CSV ``t,phase,a1..a6,laser`` (UTF-8), floats at full precision (the shortest text that
    reads back to the same float, as repr): msgspec's JSON encoder formats one array per tick
    (the phase names as raw text, no quotes), whose brackets are then dropped (5× faster than
    formatting in Python)."""
    header = ",".join(CSV_HEADER).encode()
    if not traj.n:
        return header + b"\n"
    names = [_PHASE_RAW[i] for i in traj.phase_array().tolist()]
    rows = list(zip(traj.t_array().tolist(), names, *traj.q_array().T.tolist(), traj.laser_array().tolist()))
    return b"%s\n%s\n" % (header, _json.encode(rows)[2:-2].replace(b"],[", b"\n"))


def write_csv(traj: Trajectory, path: str | Path) -> None:
    Path(path).write_bytes(to_csv_bytes(traj))


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a trajectory CSV back: dict with ``t`` (n,), ``phase`` (n,) str, ``q`` (n, 6), ``laser``."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(rows[0]) != CSV_HEADER:
        raise ValueError(f"{path}: not a LayLa trajectory CSV (header {rows[0] if rows else None})")
    body = rows[1:]
    t = np.array([float(r[0]) for r in body])
    phase = np.array([r[1] for r in body])
    q = np.array([[float(x) for x in r[2:8]] for r in body]).reshape(-1, 6)
    laser = np.array([float(r[8]) for r in body])
    return {"t": t, "phase": phase, "q": q, "laser": laser}
