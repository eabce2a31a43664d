"""Cell configuration: robot, tool, laminate placement, limits, process and network settings.

The configuration file is TOML, parsed into typed msgspec Structs. Lengths are metres, angles
in the file are degrees (keys end in ``_deg``) because people write them; every Struct offers
SI accessors (radians, 4×4 transforms) for the planning code. The defaults are those of the
reference cell (KUKA KR 210 R2700 extra laying on a flat table).
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from collections.abc import Mapping
from typing import TYPE_CHECKING, NamedTuple

import msgspec

from .robot import DEFAULT_ROBOT

if TYPE_CHECKING:
    import numpy as np

    from .robot import RobotModel


class ConfigError(ValueError):
    """A cell configuration file that cannot be used (message names the file and the key)."""


class Frame(msgspec.Struct, forbid_unknown_fields=True):
    """A rigid transform: translation (m) and fixed-axis roll/pitch/yaw (degrees)."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Translation x, y, z, m."""
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Roll, pitch, yaw about the fixed x, y, z axes, degrees."""

    def matrix(self) -> np.ndarray:
        """4×4 homogeneous transform (a new array; computed once per distinct frame)."""
        key = (tuple(self.xyz), tuple(self.rpy_deg))
        T = _FRAME_MATRICES.get(key)
        if T is None:
            import numpy as np

            from .transforms import transform  # scipy: loaded when a frame is first needed

            T = _FRAME_MATRICES[key] = transform(self.xyz, np.radians(self.rpy_deg))
        return T.copy()


#: Frame.matrix of each distinct (xyz, rpy_deg): scipy's rotation costs ~0.5 ms a call, and the
#: planner asks for the cell's frames per course.
_FRAME_MATRICES: dict[tuple, np.ndarray] = {}


class RobotConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Which robot, and the dynamic limits planning and execution must respect."""

    model: str = DEFAULT_ROBOT
    """Robot description: a shipped model name or a URDF file."""
    acc_max: float | list[float] = 2.0
    """Joint acceleration limit, rad/s² (one value for all axes or six)."""
    jerk_max: float | list[float] = 20.0
    """Joint jerk limit, rad/s³."""
    home_deg: tuple[float, float, float, float, float, float] = (90.0, -59.6, 59.6, 0.0, 90.0, 0.0)
    """Home configuration, controller axis values in degrees."""


class ProcessConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Fiber placement process parameters."""

    laydown_speed: float = 0.1
    """Requested constant TCP speed on the deposit segment, m/s."""
    extension_length: float = 0.030
    """Tangential approach/retract extension continuing the course, m."""
    lift_angle_deg: float = 10.0
    """Angle of the lift-off segment against the mold surface, degrees."""
    lift_length: float = 0.070
    """Length of the lift-off (angular) segment, m."""
    ply_thickness: float = 0.00025
    """Thickness of one ply (tow), m; used for stacking layers."""
    fit_tolerance: float = 0.00015
    """Target maximum deviation of the smoothed course from clean waypoints, m."""
    max_fit_deviation: float = 0.0005
    """A course whose smooth fit deviates more than this from its waypoints is rejected, m
    (jagged or noisy design output)."""
    min_steering_radius: float = 0.2
    """Tightest radius a tow is steered along, m; tighter zig-zags of the waypoints are smoothed."""
    min_bend_radius: float = 0.02
    """Tightest bend over the mold (normal curvature) the tool follows, m."""
    min_course_length: float = 0.020
    """Courses shorter than this (waypoint polyline, m) are not laid: an export artefact, not a course."""
    roller_radius: float = 0.03
    """Radius of the compaction roller, m: it cannot press a course into a mold that is concave
    more tightly than this along the course (normal curvature above 1/roller_radius)."""
    roller_width: float = 0.03
    """Width of the compaction roller along its axis, m: with roller_radius its collision body
    (against the obstacles and the arm), and how far across the course it rests on the mold."""
    roller_compliance: float = 0.0005
    """How far the roller's rubber gives, m: on a curved mold a course whose roller would be
    deeper in the mold anywhere but on its contact patch is planned with a warning that says where."""
    max_height_correction: float = 0.005
    """A three-column waypoint may lie at most this far off the mold surface (its height is taken
    from the surface: the terraces of design exports are 1–4 mm), m; further off, the course is
    refused: the surface (reconstructed or given) is not the one the course was designed on."""
    lift_height: float = 0.010
    """Height of the TCP above the mold at the end of the approach/retract lift, m (checked)."""


class TransferConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Scaled limits for transfer motions between courses (ruckig)."""

    velocity_scale: float = 0.10
    """Fraction of the axis speed limits."""
    acc_max: float = 2.0
    """rad/s²."""
    jerk_max: float = 20.0
    """rad/s³."""


class RsiConfig(msgspec.Struct, forbid_unknown_fields=True):
    """RSI link to the robot controller."""

    listen_host: str = "127.0.0.1"
    """Address the daemon receives the controller's RSI packets on (the RSI network interface)."""
    listen_port: int = 49152
    """UDP port of the RSI link (the controller's RSI Ethernet configuration sends to it)."""
    sensor_type: str = "ImFree"
    """``<Sen Type>`` of the replies; must match the controller's RSI Ethernet configuration."""
    cycle_ms: int = 4
    """RSI cycle, ms (4: IPO_FAST)."""
    timeout_packets: int = 100
    """Late or missing replies the controller tolerates before it stops RSI (its ``Timeout``)."""
    laser_delay_ticks: int = 0
    """Send the laser power this many cycles after the joint command it belongs to: the axes
    reach a commanded position only after the servo delay, the analog output at once. Measure
    the delay with ``layla report`` ("servo delay") and set it here (the emulator: ~6)."""
    axiscorr_deg: float | None = None
    """Half-width of the AXISCORR correction window around the RSI start position, degrees;
    None: the window reaches exactly the axis software limits (as ``layla krl export`` writes
    it for the controller)."""
    robot_host: str = "127.0.0.1"
    """The controller's address: RSI packets from any other host are ignored and reported
    ("" accepts any sender — only for tests behind a firewall)."""
    robot_port: int = 0
    """The controller's source UDP port (0: any port of ``robot_host``)."""
    rejoin_after_held: int = 2
    """After this many cycles in a row that the robot held (no reply it could take) it stands
    still: the daemon holds it there and rejoins the plan with a jerk-limited ramp instead of
    restarting at full speed (a velocity step)."""
    interlock_inputs: list[str] = msgspec.field(default_factory=lambda: ["ToolReady", "LaserReady"])
    """Digital inputs of the robot's ``<Di>`` element (``layla krl export`` wires ToolReady and
    LaserReady) that must be 1 for a course to start and stay 1 while it is laid: a course
    waits for them, and one that loses them is stopped along its path (fault ``robot-input``).
    Checked when the robot sends ``<Di>``; a robot that sends none has no interlock (the
    daemon logs it at connect). [] disables the check."""


class ZenohConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Eclipse Zenoh session, the same for every process of the cell (daemon, planner, CLI, views).
    Peer mode on loopback by default; "client" with a router (``layla router``) in ``connect``
    for a cell on a network. Off loopback the daemon, the planners and the router want TLS with
    the three certificate files below (they refuse plain TCP unless run with ``--insecure``)."""

    mode: str = "peer"
    """Zenoh session mode: "peer" (loopback rendezvous) or "client" (with a router in ``connect``)."""
    connect: list[str] = msgspec.field(default_factory=list)
    """Zenoh endpoints to connect to (e.g. "tls/10.0.0.5:7447", the router)."""
    listen: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    """Zenoh endpoints to listen on (port 0: any free port); "client" mode listens on nothing."""
    multicast_scouting: bool = False
    """Find peers by UDP multicast (off: loopback and the endpoints above only)."""
    tls_ca: str = ""
    """The cell's certificate authority, PEM: a router or process presenting a certificate it did
    not sign is refused (mutual TLS); relative paths are relative to the cell file."""
    tls_cert: str = ""
    """This process's certificate, PEM, signed by ``tls_ca``; its common name is the process's
    identity (``commands.operators``). The router's names its host (address or DNS name)."""
    tls_key: str = ""
    """The private key of ``tls_cert``, PEM (keep it mode 0600)."""
    config_file: str | None = None
    """A zenoh JSON5 configuration file used instead of the settings above (access control …)."""

    def tls(self) -> bool:
        """Whether certificates are configured."""
        return bool(self.tls_ca or self.tls_cert or self.tls_key)


class ToleranceConfig(msgspec.Struct, forbid_unknown_fields=True):
    """What a course must meet to be ``done`` (else ``deviated``), and the live monitor's limit."""

    speed_rel: float = 0.01
    """Measured laydown speed within ± this fraction of the planned speed …"""
    speed_share: float = 0.99
    """… over at least this share of the deposit."""
    path_error: float = 0.5e-3
    """Largest distance of the actual TCP from the commanded path on the deposit, m."""
    following_error: float = 0.005
    """Live monitor: largest distance of the actual TCP from where it was commanded within the
    last ``following_window``, m; beyond it the robot is stalled or blocked: stop and fault."""
    following_window: float = 0.1
    """Servo lag the monitor allows, s."""


class MoldConfig(msgspec.Struct, forbid_unknown_fields=True):
    """The mold surface the courses are laid on."""

    mesh: str | None = None
    """Mesh of the mold (STL, OBJ or PLY, metres, laminate frame); relative paths are relative to
    the cell file. None: the surface is reconstructed from the laminate's waypoints."""


class CollisionConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Collision bodies besides the arm (whose capsules are fixed by the robot model): the AFP
    head, the table, and the margin every 4 ms sample of a course, transfer and return home must
    keep. The head is a capsule along ``tool0`` z, the housing only: it ends ``head_clearance``
    above the TCP, so the roller, which presses the tow onto the laminate, is not a collision body;
    where the roller is on the mold, the head is not checked against the mold and the table (it
    rides on the surface there)."""

    head_radius: float = 0.10
    """Radius of the head capsule, m (the housing's half-width with the cable hose)."""
    head_start: float = 0.10
    """Where the head capsule's axis starts on ``tool0`` z, m (its round end reaches
    ``head_radius`` closer to the flange)."""
    head_clearance: float = 0.05
    """Height above the TCP where the housing ends, m (what is below is the roller and its fork)."""
    table: list[float] | None = None
    """Table top box xmin ymin zmin xmax ymax zmax, m, laminate frame; None: the mold box's
    footprint grown by ``table_margin``, from the table plane (the lowest waypoint; 0.1 m lower
    under a curved mold, whose surface goes on below the laminate) down by ``table_thickness``."""
    table_margin: float = 0.20
    """Default table: how far it reaches beyond the mold box on every side, m."""
    table_thickness: float = 0.10
    """Default table: thickness below the table plane, m."""
    margin: float = 0.0
    """Bodies closer than this are a collision, m (the capsules already envelope the arm)."""


class SafetyConfig(msgspec.Struct, forbid_unknown_fields=True):
    """What the planner and the daemon keep between the robot and everything else besides not
    colliding (the collision model of ``[collision]`` and ``[[obstacle]]``)."""

    min_clearance: float = 0.02
    """Smallest distance every 4 ms sample of a transfer (and return home) keeps between the
    robot's bodies and the table, mold and obstacles, m: a transfer that comes closer is lifted
    and routed through higher waypoints, and refused when none clears (a transfer's very ends,
    a course's start and end, may be closer: it leaves and enters them vertically)."""


class Obstacle(msgspec.Struct, forbid_unknown_fields=True):
    """A fixed object of the cell (fence, creel, cabinet), ``[[obstacle]]``: a box, or a mesh."""

    name: str
    """Name used in collision messages."""
    box: list[float] = msgspec.field(default_factory=list)
    """xmin ymin zmin xmax ymax zmax, m, in ``frame``."""
    frame: str = "base"
    """"base" (the robot base frame) or "laminate" (the laminate frame)."""
    mesh: str = ""
    """Instead of ``box``: an STL, OBJ or PLY file (m, in ``frame``; relative: to the cell file),
    checked as its smallest oriented bounding box (every point of the mesh is inside it: the check
    is conservative, its distances are to the box)."""


#: Cell coordinates beyond this (m, from a frame's origin) are not metres (as a laminate's).
MAX_CELL_COORDINATE = 50.0

#: What the daemon's queue does after a job fails (``[commands] after_failed_job``).
AFTER_FAILED_JOB = ("go on", "pause")


class CommandsConfig(msgspec.Struct, forbid_unknown_fields=True):
    """The daemon's command plane (``layla/<cell>/cmd/<verb>``) and what clients may send."""

    token_file: str = ""
    """Operator token: commands that move the robot or change the queue must carry it. ''
    (default): ``operator.token`` next to the queue file, created by the daemon (mode 0600)."""
    operators: list[str] = msgspec.field(default_factory=list)
    """Identities (certificate common names, signed by ``zenoh.tls_ca``) that may move the robot
    or change the queue from anywhere on the network: the client signs each such command with
    its ``zenoh.tls_key``. Others may watch (``status``, ``queue``); the operator token above
    still serves the cell computer's own operators."""
    max_enqueue_bytes: int = 8 * 2**20
    """Largest ``enqueue`` message the daemon decodes, bytes (larger: refused undecoded)."""
    max_command_bytes: int = 64 * 2**10
    """Largest message of any other command, bytes."""
    after_failed_job: str = "go on"
    """After a job fails (planner error, rejected trajectory): "go on" with the next, or "pause"."""
    lookahead: int = 3
    """Courses the daemon keeps planned ahead of the robot (ready + being planned). Each planner
    process that serves the cell plans one of them at a time, so up to this many are planned at
    once; they are laid in queue order whichever is planned first."""
    max_laminate_bytes: int = 512 * 2**20
    """Largest laminate file ``layla enqueue`` reads, bytes."""
    max_line_bytes: int = 4096
    """Longest line ``layla enqueue`` accepts in a laminate file, bytes."""


class CellConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Everything that describes one cell."""

    name: str = "cell1"
    """Cell name: the Zenoh key prefix ``layla/<name>/``; daemon, planner and clients of one cell
    must use the same name."""
    robot: RobotConfig = msgspec.field(default_factory=RobotConfig)
    tcp: Frame = msgspec.field(default_factory=lambda: Frame(xyz=(0.0, 0.00185, 0.6353)))
    """Tool centre point in ``tool0``."""
    laminate_frame: Frame = msgspec.field(
        default_factory=lambda: Frame(xyz=(0.8333, -1.4667, 0.525), rpy_deg=(0.0, 0.0, 180.0))
    )
    """Laminate (mold) frame in the robot base frame."""
    process: ProcessConfig = msgspec.field(default_factory=ProcessConfig)
    transfer: TransferConfig = msgspec.field(default_factory=TransferConfig)
    rsi: RsiConfig = msgspec.field(default_factory=RsiConfig)
    tolerance: ToleranceConfig = msgspec.field(default_factory=ToleranceConfig)
    zenoh: ZenohConfig = msgspec.field(default_factory=ZenohConfig)
    mold: MoldConfig = msgspec.field(default_factory=MoldConfig)
    records_dir: str = "records"
    """Where the daemon writes course records (relative: to the daemon's current directory)."""
    queue_db: str = "layla-queue.sqlite"
    """The daemon's persistent queue, SQLite (relative: to the daemon's current directory)."""
    commands: CommandsConfig = msgspec.field(default_factory=CommandsConfig)
    collision: CollisionConfig = msgspec.field(default_factory=CollisionConfig)
    safety: SafetyConfig = msgspec.field(default_factory=SafetyConfig)
    obstacle: list[Obstacle] = msgspec.field(default_factory=list)
    """Fixed obstacles (fence, creel, cabinet) as boxes or meshes, checked against the arm and the
    head at every 4 ms sample. Write each as a table of its own instead of this line, e.g.
        [[obstacle]]
        name = "creel"
        frame = "laminate"   # or "base" (the default): the frame of the box
        box = [0.1, 0.1, 0.2, 0.3, 0.3, 0.5]   # xmin ymin zmin xmax ymax zmax, m
        # mesh = "creel.stl"  # instead of box: STL/OBJ/PLY in m, checked as its bounding box"""

    # --- SI accessors -------------------------------------------------------------------
    def robot_model(self) -> RobotModel:
        """The robot description with this cell's acceleration and jerk limits."""
        import numpy as np

        from .robot import load_robot

        return load_robot(
            self.robot.model, np.asarray(self.robot.acc_max, float), np.asarray(self.robot.jerk_max, float)
        )

    def tcp_matrix(self) -> np.ndarray:
        return self.tcp.matrix()

    def laminate_matrix(self) -> np.ndarray:
        return self.laminate_frame.matrix()

    def home(self) -> np.ndarray:
        """Home joints, rad."""
        import numpy as np

        return np.radians(np.asarray(self.robot.home_deg, float))


def default_cell() -> CellConfig:
    return CellConfig()


def load_cell(path: str | Path | None) -> CellConfig:
    """Read a cell TOML file (``None`` → defaults). Raises :class:`ConfigError` with the file name."""
    if path is None:
        return default_cell()
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: cell configuration file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    try:
        cfg = msgspec.convert(raw, CellConfig)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{path}: {e}") from None
    for key, v in (("robot.acc_max", cfg.robot.acc_max), ("robot.jerk_max", cfg.robot.jerk_max)):
        arr = list(v) if isinstance(v, (list, tuple)) else [v]
        if len(arr) not in (1, 6) or not all(math.isfinite(x) and x > 0 for x in arr):
            raise ConfigError(f"{path}: `{key}` must be one positive number or six")
    if not (0 < cfg.process.laydown_speed < 2.0):
        raise ConfigError(f"{path}: `process.laydown_speed` = {cfg.process.laydown_speed} m/s is not in (0, 2)")
    if not (cfg.process.min_course_length >= 0.0 and math.isfinite(cfg.process.min_course_length)):
        raise ConfigError(f"{path}: `process.min_course_length` must be a length >= 0 (m)")
    if not (0 < cfg.transfer.velocity_scale <= 1.0):
        raise ConfigError(f"{path}: `transfer.velocity_scale` must be in (0, 1]")
    for key in ("roller_radius", "roller_width", "lift_height", "max_height_correction"):
        v = getattr(cfg.process, key)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{path}: `process.{key}` must be a positive length in m, got {v}")
    if not (math.isfinite(cfg.process.roller_compliance) and cfg.process.roller_compliance >= 0):
        raise ConfigError(f"{path}: `process.roller_compliance` must be a length >= 0 (m)")
    if cfg.mold.mesh is not None:
        mesh = Path(cfg.mold.mesh).expanduser()
        if not mesh.is_absolute():
            mesh = path.parent / mesh
        if not mesh.is_file():
            raise ConfigError(f"{path}: `mold.mesh` = {cfg.mold.mesh!r}: no such file ({mesh})")
        cfg = msgspec.structs.replace(cfg, mold=MoldConfig(mesh=str(mesh)))
    col = cfg.collision
    for key in ("head_radius", "head_start", "head_clearance", "table_margin", "table_thickness", "margin"):
        v = getattr(col, key)
        if not (math.isfinite(v) and v >= 0 and (v > 0 or key in ("head_start", "margin"))):
            raise ConfigError(
                f"{path}: `collision.{key}` must be a {'non-negative' if key in ('head_start', 'margin') else 'positive'} length in m, got {v}"
            )
    mc = cfg.safety.min_clearance
    if not (math.isfinite(mc) and mc >= 0):
        raise ConfigError(f"{path}: `safety.min_clearance` must be a non-negative length in m, got {mc}")
    boxes = [("collision.table", col.table)] if col.table is not None else []
    obstacles = []
    for k, ob in enumerate(cfg.obstacle):
        what = f"obstacle {k + 1} ({ob.name!r})"
        if ob.frame not in ("base", "laminate"):
            raise ConfigError(f'{path}: {what}: `frame` = {ob.frame!r} is not "base" or "laminate"')
        if bool(ob.box) == bool(ob.mesh):
            raise ConfigError(f"{path}: {what}: give either `box` or `mesh`, not {'both' if ob.box else 'neither'}")
        if ob.mesh:
            mesh = Path(ob.mesh).expanduser()
            if not mesh.is_absolute():
                mesh = path.parent / mesh
            if not mesh.is_file():
                raise ConfigError(f"{path}: {what}: `mesh` = {ob.mesh!r}: no such file ({mesh})")
            ob = msgspec.structs.replace(ob, mesh=str(mesh))
        else:
            boxes.append((f"{what} `box`", ob.box))
            far = max((abs(x) for x in ob.box if math.isfinite(x)), default=0.0)
            if far > MAX_CELL_COORDINATE:
                raise ConfigError(
                    f"{path}: {what} `box` reaches {far:g} m from the frame's origin, beyond any robot cell: "
                    "a box is given in metres; is this one in millimetres (divide by 1000)?"
                )
        obstacles.append(ob)
    cfg = msgspec.structs.replace(cfg, obstacle=obstacles)
    for key, b in boxes:
        if len(b) != 6 or not all(math.isfinite(x) for x in b) or not all(b[i + 3] > b[i] for i in range(3)):
            raise ConfigError(
                f"{path}: {key} must be six numbers xmin ymin zmin xmax ymax zmax (m) with "
                f"each max above its min, got {list(b)}"
            )
    cfg = _check_zenoh(cfg, path)
    c = cfg.commands
    for op in c.operators:
        if not op or not op.strip() or len(op) > 256:
            raise ConfigError(f"{path}: `commands.operators`: {op!r} is not a certificate common name")
    if c.after_failed_job not in AFTER_FAILED_JOB:
        raise ConfigError(
            f"{path}: `commands.after_failed_job` = {c.after_failed_job!r} is not one of "
            + ", ".join(repr(x) for x in AFTER_FAILED_JOB)
        )
    if not 1 <= c.lookahead <= 100_000:
        raise ConfigError(f"{path}: `commands.lookahead` = {c.lookahead} must be a number of courses from 1 to 100000")
    for key in ("max_enqueue_bytes", "max_command_bytes", "max_laminate_bytes", "max_line_bytes"):
        if getattr(c, key) < 1024:
            raise ConfigError(f"{path}: `commands.{key}` = {getattr(c, key)} must be at least 1024 bytes")
    return cfg


#: Zenoh link protocols an endpoint may name.
ZENOH_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream")
ZENOH_MODES = ("peer", "client")


def _check_zenoh(cfg: CellConfig, path: Path) -> CellConfig:
    """The ``[zenoh]`` section checked, with certificate paths made absolute (relative: to the
    cell file). Raises :class:`ConfigError` naming the key."""
    z = cfg.zenoh
    if z.mode not in ZENOH_MODES:
        raise ConfigError(f"{path}: `zenoh.mode` = {z.mode!r} is not one of {', '.join(ZENOH_MODES)}")
    if z.mode == "client" and not z.connect and not z.config_file:
        raise ConfigError(
            f'{path}: `zenoh.mode` = "client" needs `zenoh.connect` (the router, e.g. "tls/10.0.0.5:7447")'
        )
    for key in ("connect", "listen"):
        for ep in getattr(z, key):
            proto, sep, addr = ep.partition("/")
            if not sep or proto not in ZENOH_PROTOCOLS or not addr:
                raise ConfigError(
                    f"{path}: `zenoh.{key}`: {ep!r} is not a zenoh endpoint (PROTOCOL/ADDRESS:PORT, e.g. "
                    f'"tls/10.0.0.5:7447"; protocols {", ".join(ZENOH_PROTOCOLS)})'
                )
            if proto == "tls" and not (z.tls_ca and z.tls_cert and z.tls_key):
                raise ConfigError(
                    f"{path}: `zenoh.{key}`: {ep!r} is TLS but the certificates are not all set "
                    "(`zenoh.tls_ca`, `zenoh.tls_cert`, `zenoh.tls_key`)"
                )
    paths = {}
    for key in ("tls_ca", "tls_cert", "tls_key"):
        v = getattr(z, key)
        if not v:
            continue
        f = Path(v).expanduser()
        if not f.is_absolute():
            f = path.parent / f
        if not f.is_file():
            raise ConfigError(f"{path}: `zenoh.{key}` = {v!r}: no such file ({f})")
        paths[key] = str(f)
    if z.tls() and len(paths) != 3:
        missing = [k for k in ("tls_ca", "tls_cert", "tls_key") if k not in paths]
        raise ConfigError(
            f"{path}: TLS needs all three of `zenoh.tls_ca`, `tls_cert`, `tls_key` (missing: {', '.join(missing)})"
        )
    if paths:
        cfg = msgspec.structs.replace(cfg, zenoh=msgspec.structs.replace(z, **paths))
    return cfg


# --------------------------------------------------------------------------------------------
# where the cell file comes from
# --------------------------------------------------------------------------------------------
#: Environment variable naming the cell file when no ``--cell`` is given.
CELL_ENV = "LAYLA_CELL"
#: The cell file of a cell computer (looked up after ``$LAYLA_CELL`` and ``./cell.toml``).
SYSTEM_CELL_FILE = Path("/etc/layla/cell.toml")
#: The file name looked up in the current directory.
LOCAL_CELL_FILE = "cell.toml"


class CellSource(NamedTuple):
    """Which cell file a process uses and why: ``path`` None means the built-in reference cell."""

    path: Path | None
    origin: str
    """``--cell``, ``$LAYLA_CELL``, ``./cell.toml``, ``/etc/layla/cell.toml`` or ``built-in``."""

    def describe(self) -> str:
        """One line for logs: the file and why it was chosen."""
        if self.path is None:
            return (
                f"built-in reference cell (no --cell, ${CELL_ENV}, ./{LOCAL_CELL_FILE} or "
                f"{SYSTEM_CELL_FILE}; records and queue relative to the current directory)"
            )
        return f"{self.path} (from {self.origin})"


def find_cell_file(
    explicit: str | Path | None = None,
    *,
    env: Mapping[str, str] | None = None,
    cwd: Path | None = None,
    system: Path = SYSTEM_CELL_FILE,
) -> CellSource:
    """The cell file to use, in this order: ``explicit`` (``--cell``), ``$LAYLA_CELL``,
    ``./cell.toml``, ``/etc/layla/cell.toml``, else the built-in reference cell.

    ``explicit`` and ``$LAYLA_CELL`` are taken as given even if the file is missing (loading
    then says so: a name the user gave is never silently skipped); the two standard places are
    used only when the file exists.
    """
    env = os.environ if env is None else env
    if explicit:
        return CellSource(Path(explicit), "--cell")
    if env.get(CELL_ENV):
        return CellSource(Path(env[CELL_ENV]), f"${CELL_ENV}")
    local = (Path.cwd() if cwd is None else Path(cwd)) / LOCAL_CELL_FILE
    if local.is_file():
        return CellSource(local, f"./{LOCAL_CELL_FILE}")
    if system.is_file():
        return CellSource(system, str(system))
    return CellSource(None, "built-in")


def locate_cell(explicit: str | Path | None = None, **where) -> tuple[CellConfig, CellSource]:
    """:func:`find_cell_file` then :func:`load_cell`: the configuration and where it came from."""
    src = find_cell_file(explicit, **where)
    return load_cell(src.path), src


# --------------------------------------------------------------------------------------------
# the cell file as text: commented template, effective values, JSON Schema
# --------------------------------------------------------------------------------------------
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a Struct (the string literal after each field), by field name.

    Python keeps none of them at run time, so they are read from the class's source."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    node = tree.body[0]
    assert isinstance(node, ast.ClassDef)
    body = node.body
    out: dict[str, str] = {}
    for stmt, nxt in zip(body, body[1:]):
        if (
            isinstance(stmt, ast.AnnAssign)
            and isinstance(stmt.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            out[stmt.target.id] = inspect.cleandoc(nxt.value.value)
    return out


def _struct_doc(cls: type) -> str:
    import inspect

    return inspect.cleandoc(cls.__doc__ or "")


def _comment_lines(text: str) -> list[str]:
    return [ln.rstrip() for para in text.splitlines() for ln in ([para] if para.strip() else [""])]


def cell_toml(
    cfg: CellConfig | None = None,
    *,
    comments: bool = True,
    header: str | None = None,
    defaults: CellConfig | None = None,
) -> str:
    """``cfg`` (default: the built-in cell) as TOML: every key, in the order of the Structs.

    With ``comments``, each table and key carries its docstring from this module, and a key whose
    value is unset (None: TOML has no null) is written commented out. With ``defaults``, a key
    whose value differs from it says so (``# default: …``) on its line. ``load_cell`` of the
    text gives ``cfg`` back."""
    import tomlkit

    cfg = default_cell() if cfg is None else cfg
    doc = tomlkit.document()
    if header:
        for ln in _comment_lines(header):
            doc.add(tomlkit.comment(ln))
        doc.add(tomlkit.nl())
    _fill(doc, cfg, comments, top=True, base=defaults)
    return tomlkit.dumps(doc)


def _fill(
    container, obj: msgspec.Struct, comments: bool, top: bool = False, doc: str = "", base: msgspec.Struct | None = None
) -> None:
    import tomlkit

    cls = type(obj)
    docs = field_docs(cls) if comments else {}
    if comments and not top:
        for ln in _comment_lines("\n".join(x for x in (doc, _struct_doc(cls)) if x)):
            container.add(tomlkit.comment(ln))
        container.add(tomlkit.nl())
    fields = [(f, getattr(obj, f)) for f in cls.__struct_fields__]
    scalars = [(f, v) for f, v in fields if not isinstance(v, msgspec.Struct)]
    tables = [(f, v) for f, v in fields if isinstance(v, msgspec.Struct)]
    for f, v in scalars:
        if comments and f in docs:
            for ln in _comment_lines(docs[f]):
                container.add(tomlkit.comment(ln))
        d = None if base is None else getattr(base, f)
        changed = base is not None and msgspec.to_builtins(v) != msgspec.to_builtins(d)
        if v is None:
            if comments or changed:
                container.add(
                    tomlkit.comment(f"{f} =   (not set)" + (f"   default: {_toml_inline(d)}" if changed else ""))
                )
        else:
            item = tomlkit.item(msgspec.to_builtins(v))
            if changed:
                item.comment("default: " + ("not set" if d is None else _toml_inline(d)))
            container.add(f, item)
    for f, v in tables:
        if top:
            container.add(tomlkit.nl())
        t = tomlkit.table()
        _fill(t, v, comments, doc=docs.get(f, ""), base=None if base is None else getattr(base, f))
        container.add(f, t)


def _toml_inline(v) -> str:
    import tomlkit

    return tomlkit.item(msgspec.to_builtins(v)).as_string()


def dump_cell(cfg: CellConfig) -> str:
    """The configuration as TOML text without comments."""
    return cell_toml(cfg, comments=False)


def cell_schema() -> dict:
    """JSON Schema of the cell file (for editors), with the docstrings as descriptions."""
    schema = msgspec.json.schema(CellConfig)
    structs = {
        c.__name__: c
        for c in (
            CellConfig,
            Frame,
            RobotConfig,
            ProcessConfig,
            TransferConfig,
            RsiConfig,
            ZenohConfig,
            ToleranceConfig,
            MoldConfig,
            CommandsConfig,
            CollisionConfig,
            Obstacle,
        )
    }
    for name, d in schema.get("$defs", {}).items():
        cls = structs.get(name)
        if cls is None:
            continue
        for f, text in field_docs(cls).items():
            if f in d.get("properties", {}):
                d["properties"][f].setdefault("description", text)
    schema["title"] = "LayLa cell file"
    return schema


def shipped_cell_path(name: str = "reference") -> Path:
    """A cell file shipped in the package (``reference``: what ``layla cell init`` writes)."""
    from importlib import resources

    return Path(str(resources.files("layla_planner") / "data" / "cells" / f"{name}.toml"))
