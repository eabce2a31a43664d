"""Heavy preparation work of the daemon, run in its worker *process* (not a thread).

A worker thread holding the GIL while the OS runs something else would make the real-time
reply path wait for the GIL (priority inversion); a separate process shares nothing with it.
These functions take and return plain arrays and picklable values; the robot model is loaded
in the worker by name and cached.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from layla_planner.cell import CellConfig
from layla_planner.collision import (
    REPORT_RANGE,
    CollisionModel,
    cell_collision_model,
    check_samples,
    closest,
    contact_mask,
)
from layla_planner.robot import RobotModel, load_robot
from layla_planner.trajectory import decode

from .safety import check_commands, validate_trajectory
from layla_planner.transfer import (
    TransferError,
    joint_arc,
    path_stop_bounds,
    plan_clear_transfer,
    plan_rejoin,
    plan_transfer,
)

#: (name, acc_max tuple, jerk_max tuple): how the daemon names its robot model to the worker.
RobotSpec = tuple[str, tuple[float, ...], tuple[float, ...]]


def robot_spec(robot: RobotModel) -> RobotSpec:
    return robot.name, tuple(map(float, robot.acc_max)), tuple(map(float, robot.jerk_max))


@lru_cache(maxsize=4)
def _robot(spec: RobotSpec) -> RobotModel:
    name, acc, jerk = spec
    return load_robot(name, np.asarray(acc), np.asarray(jerk))


#: Collision models built in this worker, by (cell, mold box, mold): built once, used for every check.
_MODELS: dict[tuple[bytes, bytes, bytes], CollisionModel] = {}
#: The cell's ``[mold] mesh`` fitted in this worker: (path, content digest, height field).
_MESH: list[tuple[str, str, object]] = []


def _collision(spec: RobotSpec, cell: CellConfig, box, mold: bytes | None = None) -> CollisionModel:
    """The cell's collision model with the mold ``box`` (None: none) and, for a curved mold, its
    surface as the body (``mold``: the job's msgpack :class:`~layla_planner.messages.MoldData`
    as the enqueuing client sent it — the reconstruction itself, or the digest of a mesh this
    daemon's own cell file names, read and fitted here), cached in the worker. The surface is
    never the planner's: a planner's reply cannot change what its trajectory is checked
    against."""
    import msgspec

    key = (
        msgspec.json.encode(cell, enc_hook=float),
        b"" if box is None else np.concatenate((box.lo, box.hi, [box.table_z])).astype(float).tobytes(),
        mold or b"",
    )
    cm = _MODELS.get(key)
    if cm is None:
        if len(_MODELS) > 8:
            _MODELS.clear()
        cm = _MODELS[key] = cell_collision_model(cell, box, _robot(spec), surface=_surface(cell, mold))
    return cm


def _surface(cell: CellConfig, mold: bytes | None):
    """The mold's collision body of a job (see :func:`_collision`), or None."""
    import msgspec

    from layla_planner.messages import MoldData

    if not mold:
        return None
    md = msgspec.msgpack.decode(mold, type=MoldData)
    if not md.body:
        return None
    if md.source != "mesh":
        return md.collision_surface()
    from layla_planner.surface import SurfaceError, file_digest, mesh_surface

    path = cell.mold.mesh
    if path is None:
        raise TransferError(
            "the course was enqueued for a mold mesh, but this daemon's cell file names none "
            "([mold] mesh): its surface cannot be checked"
        )
    try:
        digest = file_digest(path)
        if not _MESH or _MESH[0][:2] != (str(path), digest):
            _MESH[:] = [(str(path), digest, mesh_surface(path)[0])]
    except SurfaceError as e:
        raise TransferError(f"the mold mesh cannot be checked against: {e}") from None
    if md.mesh != digest:
        raise TransferError(
            f"the course was fitted to another mold mesh than this daemon's {path} (content digest "
            f"{md.mesh[:12]}… against {digest[:12]}…): its surface cannot be checked"
        )
    return md.collision_surface(_MESH[0][2])


def check_collision(
    spec: RobotSpec,
    cell: CellConfig,
    box,
    q: np.ndarray,
    dt: float,
    what: str,
    phase: np.ndarray | None = None,
    s: np.ndarray | None = None,
    mold: bytes | None = None,
) -> None:
    """Raise :class:`TransferError` when a block of commands q (K, 6) brings two bodies of the
    cell's collision model closer than its margin (the pair, the sample's time and arc length
    and the penetration in the message). ``phase`` and ``s`` (a course's): the head may touch
    the mold where the roller is on it."""
    contact = None if phase is None or s is None else contact_mask(phase, s, cell.process.extension_length)
    rep = check_samples(_collision(spec, cell, box, mold), q, contact, closest=False)
    if not rep.ok:
        raise TransferError(f"{what} collides: {rep.describe(np.arange(len(q)) * dt, s)}")


#: A stop's sample has the roller on the mold (:func:`stop_contact`) where the TCP is within
#: this (m) of the mold's surface (a flat mold: of its box's height range).
STOP_CONTACT_TOL = 2e-3


def stop_contact(cm: CollisionModel, cell: CellConfig, box, q: np.ndarray) -> np.ndarray:
    """(K,) bool: the samples of a stop q (K, 6) where the roller is on the mold — as the course's
    :func:`~layla_planner.collision.contact_mask` has them (the deposit and its tangential
    extensions, where the head's pose is the surface's): the TCP within
    :data:`STOP_CONTACT_TOL` of the mold's surface (a curved mold's surface body; else the mold
    box's height range) and within the box's footprint grown by ``process.extension_length``.
    A stop along the course lies on its path, so its samples there are the course's own. None
    without a mold box: no contact."""
    from layla_planner.kinematics import fk_tcp

    q = np.atleast_2d(np.asarray(q, float))
    if box is None:
        return np.zeros(len(q), bool)
    T = cell.laminate_matrix()
    p = (fk_tcp(cm.robot, q, cell.tcp_matrix())[:, :3, 3] - T[:3, 3]) @ T[:3, :3]  # laminate frame
    lo, hi = np.asarray(box.lo, float), np.asarray(box.hi, float)
    ext = cell.process.extension_length + STOP_CONTACT_TOL
    inside = np.all((p[:, :2] >= lo[:2] - ext) & (p[:, :2] <= hi[:2] + ext), axis=1)
    if cm.surface is not None:
        on = np.abs(p[:, 2] - cm.surface.height(p[:, :2])) <= STOP_CONTACT_TOL
    else:
        on = (p[:, 2] >= min(lo[2], float(box.table_z)) - STOP_CONTACT_TOL) & (p[:, 2] <= hi[2] + STOP_CONTACT_TOL)
    return inside & on


def stop_clearance(spec: RobotSpec, cell: CellConfig, box, q: np.ndarray, dt: float, mold: bytes | None = None) -> str:
    """'' when an abort stop q (K, 6) keeps ``safety.min_clearance`` from every collision body
    (the head not against the mold box and the table where the roller is on the mold,
    :func:`stop_contact`, as for the course it stops on); else what it does (it is streamed
    already: said in the record, not refused)."""
    cm = _collision(spec, cell, box, mold)
    mc = cell.safety.min_clearance
    keep = max(mc, cm.margin)
    d, j, k = closest(cm, q, stop_contact(cm, cell, box, q), cutoff=keep + REPORT_RANGE)
    if d >= keep:
        return ""
    a, b = cm.pair_of(j)
    at = f"{k * dt:.3f} s into the stop"
    if d < 0.0:
        return f"the abort stop collides: {a} penetrates {b} by {-d * 1e3:.1f} mm at {at} (the stop was streamed: stopping comes first)"
    if d < cm.margin:
        return (
            f"the abort stop collides: {a} comes within {d * 1e3:.1f} mm of {b} at {at}, below the "
            f"{cm.margin * 1e3:g} mm collision margin (the stop was streamed: stopping comes first)"
        )
    return f"the abort stop comes within {d * 1e3:.1f} mm of {b} ({a}, {at}), below the {mc * 1e3:g} mm clearance (safety.min_clearance)"


def transfer(
    spec: RobotSpec,
    limits,
    dt: float,
    q0: np.ndarray,
    q1: np.ndarray,
    box,
    tcp: np.ndarray,
    cell: CellConfig | None = None,
    mold: bytes | None = None,
) -> np.ndarray:
    """A transfer q0 → q1 (rest to rest) that clears the mold ``box`` (straight if None) and,
    with ``cell``, keeps ``safety.min_clearance`` from its collision bodies (re-routed through
    raised waypoints when the direct one does not; :func:`plan_clear_transfer`)."""
    if box is None:
        return plan_transfer(q0, q1, limits, dt)
    cm = None if cell is None else _collision(spec, cell, box, mold)
    mc = 0.0 if cell is None else cell.safety.min_clearance
    return plan_clear_transfer(
        q0, q1, limits, dt, robot=_robot(spec), tcp=tcp, box=box, collision=cm, min_clearance=mc
    ).q


def checked_transfer(
    spec: RobotSpec,
    limits,
    dt: float,
    q0,
    q1,
    box,
    tcp,
    tail,
    rsi_start,
    axiscorr,
    cell: CellConfig | None = None,
    mold: bytes | None = None,
) -> np.ndarray:
    """:func:`transfer`, checked as it would be streamed after the commands ``tail`` (3, 6), and
    against the ``cell``'s collision model (every sample)."""
    q = transfer(spec, limits, dt, q0, q1, box, tcp, cell, mold)
    chk = check_commands(q, tail, _robot(spec), rsi_start, axiscorr, dt)
    if not chk.ok:
        raise TransferError(f"transfer rejected by the safety check: {chk.message}")
    if cell is not None:
        check_collision(spec, cell, box, q, dt, "the transfer", mold=mold)
    return q


def course_transfer(
    spec: RobotSpec,
    limits,
    dt: float,
    q_from,
    q_course: np.ndarray,
    s_course: np.ndarray,
    box,
    tcp,
    tail,
    rsi_start,
    axiscorr,
    cell: CellConfig | None = None,
    phase: np.ndarray | None = None,
    mold: bytes | None = None,
) -> tuple[np.ndarray, tuple[float, float] | None]:
    """The transfer to a course's first sample, transfer and course checked as one stream after
    the commands ``tail`` (3, 6) and, with ``cell``, both against its collision model at every
    sample (the course with its ``phase``; a curved mold's surface from the job's ``mold``, see
    :func:`_collision`); and the course's bounds for an abort along its path
    (:func:`~layla_planner.transfer.path_stop_bounds`; None when no stop along it fits)."""
    robot = _robot(spec)
    tr = transfer(spec, limits, dt, q_from, q_course[0], box, tcp, cell, mold)
    chk = check_commands(np.concatenate((tr, q_course)), tail, robot, rsi_start, axiscorr, dt)
    if not chk.ok:
        raise TransferError(chk.message)
    if cell is not None:
        check_collision(spec, cell, box, tr, dt, "the transfer to the course", mold=mold)
        check_collision(spec, cell, box, q_course, dt, "the course", phase, s_course, mold)
    try:
        bounds = path_stop_bounds(q_course, s_course, robot, dt)
    except TransferError:
        bounds = None
    return tr, bounds


def check_plan(spec: RobotSpec, dt: float, blob: bytes) -> list[str]:
    """Why an encoded trajectory must not be streamed (empty: it may)."""
    try:
        traj = decode(blob)
    except Exception as e:  # msgspec.DecodeError and anything a hostile blob may raise
        return [f"undecodable trajectory: {e}"]
    return validate_trajectory(traj, _robot(spec), dt=dt)


def rejoin(spec: RobotSpec, dt: float, q: np.ndarray, h: int, rsi_start, axiscorr) -> tuple[np.ndarray, int]:
    """A jerk-limited ramp from rest at tick ``h`` of the segment ``q`` back onto it
    (:func:`~layla_planner.transfer.plan_rejoin`), checked with the rest of the segment after
    the robot's view of the hold (q[h] three times); returns ``(q_ramp, j)``.

    Path bounds: along the joint-space arc length u the joints move as q′(u)·u̇ with |q′| ≤ 1
    per joint, so ü ≤ a_max / max|q′| keeps the acceleration within the limits where the path
    is straight; curvature is left to the check, and the bounds are halved until the ramp and
    the rest of the segment pass it (a course's arcs, a transfer's vias, where it is at rest)."""
    robot = _robot(spec)
    u = joint_arc(q)
    near = slice(h, min(h + 1000, len(q) - 1))
    du = np.diff(u)[near]
    moving = du > 1e-12
    dqdu = np.abs(np.diff(q, axis=0)[near][moving] / du[moving, None]) if moving.any() else np.ones((1, 6))
    d = np.maximum(dqdu.max(axis=0), 1e-6)
    A = 0.5 * float(np.min(np.asarray(robot.acc_max, float) / d))
    J = 0.5 * float(np.min(np.asarray(robot.jerk_max, float) / d))
    held = np.repeat(q[h][None], 3, axis=0)
    why = "no rejoin found"
    for _ in range(6):
        try:
            qr, j = plan_rejoin(q, h, dt, A, J)
        except TransferError as e:
            why = str(e)
        else:
            chk = check_commands(np.concatenate((qr, q[j + 1 :])), held, robot, rsi_start, axiscorr, dt)
            if chk.ok:
                return qr, j
            why = f"the rejoin fails the safety check: {chk.message}"
        A, J = A / 2, J / 2
    # near a rest of the plan (a via, the end): the plan itself may continue from the hold, or a
    # short rest-to-rest move reaches that rest and the plan goes on from there
    if h + 1 < len(q) and check_commands(q[h + 1 :], held, robot, rsi_start, axiscorr, dt).ok:
        return q[h + 1 : h + 2].copy(), h + 1
    step = np.diff(u)
    rest = h + 1 + np.flatnonzero(step[h + 1 :] <= 1e-3 * float(step.max()))
    for k in list(rest[:3]) + [len(q) - 1]:
        k = int(k)
        qt = plan_transfer(
            q[h],
            q[k],
            (
                np.asarray(robot.vel_max, float),
                0.5 * np.asarray(robot.acc_max, float),
                0.5 * np.asarray(robot.jerk_max, float),
            ),
            dt,
        )
        qt[-1] = q[k]
        if check_commands(np.concatenate((qt, q[k + 1 :])), held, robot, rsi_start, axiscorr, dt).ok:
            return qt, k
    raise TransferError(why)
