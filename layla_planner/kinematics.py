"""Forward and inverse kinematics of a :class:`~layla_planner.robot.RobotModel`, vectorised.

Frames: poses are 4×4 homogeneous transforms of ``tool0`` (the robot flange frame) in the robot
base frame, metres. Joint values are controller axis values (rad), shape (K, 6).
Tool centre point (TCP) poses are ``flange @ tcp`` with the tool transform from the cell.
"""

from __future__ import annotations

import numpy as np

from .robot import RobotModel
from .transforms import stack_product


def axis_angle_matrices(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) about a fixed unit ``axis`` (3,) by ``angle`` (K,) rad."""
    angle = np.asarray(angle, float)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    C = 1.0 - c
    R = np.empty(angle.shape + (3, 3))
    R[..., 0, 0] = c + x * x * C
    R[..., 0, 1] = x * y * C - z * s
    R[..., 0, 2] = x * z * C + y * s
    R[..., 1, 0] = y * x * C + z * s
    R[..., 1, 1] = c + y * y * C
    R[..., 1, 2] = y * z * C - x * s
    R[..., 2, 0] = z * x * C - y * s
    R[..., 2, 1] = z * y * C + x * s
    R[..., 2, 2] = c + z * z * C
    return R


def joint_frames(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """Frames of all six joints after rotation, in the base frame: (K, 6, 4, 4).

    When every joint origin is a pure translation and every axis a ± coordinate axis (the KUKA
    arms), each step rotates two columns of the frame in their plane (4 products per row instead
    of a 3×3 matrix product; equal to the general product within a few ulps)."""
    q = np.atleast_2d(np.asarray(q, float))
    axes = _coordinate_axes(robot)
    if axes is not None:
        return _joint_frames_axis_aligned(robot, q, axes)
    K = q.shape[0]
    out = np.empty((K, 6, 4, 4))
    T = np.broadcast_to(np.eye(4), (K, 4, 4)).copy()
    for i in range(6):
        T = T @ robot.joint_origins[i]
        Rj = axis_angle_matrices(robot.joint_axes[i], q[:, i])
        T[:, :3, :3] = T[:, :3, :3] @ Rj
        out[:, i] = T
    return out


def _coordinate_axes(robot: RobotModel) -> list[tuple[int, int, int, float]] | None:
    """Per joint (k, i, j, σ): its axis is σ·e_k, and (i, j) the columns it turns (e_i → e_j);
    None unless every joint origin is a pure translation and every axis a ± coordinate axis.
    Cached per robot."""
    if robot not in _AXES_CACHE:
        out: list[tuple[int, int, int, float]] | None = []
        for origin, axis in zip(robot.joint_origins, robot.joint_axes):
            k = int(np.argmax(np.abs(axis)))
            if not (np.array_equal(origin[:3, :3], np.eye(3)) and abs(axis[k]) == 1.0 and np.sum(axis != 0) == 1):
                out = None
                break
            assert out is not None
            out.append((k, (k + 1) % 3, (k + 2) % 3, float(axis[k])))
        _AXES_CACHE[robot] = out
    return _AXES_CACHE[robot]


def _joint_frames_axis_aligned(robot: RobotModel, q: np.ndarray, axes) -> np.ndarray:
    K = q.shape[0]
    out = np.zeros((K, 6, 4, 4))
    out[:, :, 3, 3] = 1.0
    eye = np.eye(3)
    cols = [np.broadcast_to(eye[:, m], (K, 3)) for m in range(3)]  # the frame's axes, (K, 3) each
    p = np.zeros((K, 3))
    cq, sq = np.cos(q), np.sin(q)
    for n, (k, i, j, sign) in enumerate(axes):
        for m, tm in enumerate(robot.joint_origins[n][:3, 3]):
            if tm != 0.0:
                p = p + cols[m] * tm
        c, s = cq[:, n, None], sign * sq[:, n, None]
        # R · Rot(σ e_k, θ): e_i ↦ c e_i + σ s e_j, e_j ↦ −σ s e_i + c e_j
        cols[i], cols[j] = c * cols[i] + s * cols[j], c * cols[j] - s * cols[i]
        for m in range(3):
            out[:, n, :3, m] = cols[m]
        out[:, n, :3, 3] = p
    return out


def joint_points(robot: RobotModel, q: np.ndarray, joint: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Base-frame positions (K, n, 3) (m) of points H (n, 3) fixed in the frames of joints
    ``joint`` (n,) (0–5: the frames of :func:`joint_frames`, after rotation) at joint values q
    (K, 6) (rad): ``joint_frames(robot, q)[:, joint] @ (H, 1)`` with the same arithmetic, bit for
    bit. On an arm whose axes are coordinate axes the frames are not stored: the chain runs up to
    the last joint asked for and each joint's points are placed as it is passed (the collision
    check's capsule ends: a (K, 6, 4, 4) array for one capsule's frame was most of its cost)."""
    q = np.atleast_2d(np.asarray(q, float))
    joint, H = np.asarray(joint, int), np.asarray(H, float).reshape(-1, 3)
    axes = _coordinate_axes(robot)
    if axes is None:
        Fc = joint_frames(robot, q)[:, joint, :3, :]
        return Fc[..., 0] * H[:, None, 0] + Fc[..., 1] * H[:, None, 1] + Fc[..., 2] * H[:, None, 2] + Fc[..., 3]
    K = q.shape[0]
    out = np.empty((len(joint), 3, K))
    if not len(joint):
        return out.transpose(2, 0, 1)
    groups: list[list[int]] = [[] for _ in range(6)]  # each joint's points (a Python list: ≤ ~20 of them)
    for e, n in enumerate(joint.tolist()):
        groups[n].append(e)
    last = max(n for n in range(6) if groups[n]) + 1
    qt = np.ascontiguousarray(q[:, :last].T)  # (last, K): every product below runs along K
    cq, sq = np.cos(qt), np.sin(qt)
    eye = np.eye(3)
    cols = [np.broadcast_to(eye[:, m, None], (3, K)) for m in range(3)]  # the frame's axes, (3, K) each
    p = np.zeros((3, K))
    for n in range(last):
        k, i, j, sign = axes[n]
        for m, tm in enumerate(robot.joint_origins[n][:3, 3]):
            if tm != 0.0:
                p = p + cols[m] * tm
        c, s = cq[n], sq[n] if sign == 1.0 else sign * sq[n]
        # R · Rot(σ e_k, θ): e_i ↦ c e_i + σ s e_j, e_j ↦ −σ s e_i + c e_j (as _joint_frames_axis_aligned)
        cols[i], cols[j] = c * cols[i] + s * cols[j], c * cols[j] - s * cols[i]
        at = groups[n]
        if at:
            h = H[at][:, :, None, None]  # (a, 3, 1, 1)
            out[at] = cols[0] * h[:, 0] + cols[1] * h[:, 1] + cols[2] * h[:, 2] + p
    return out.transpose(2, 0, 1)


_AXES_CACHE: "weakref.WeakKeyDictionary[RobotModel, list | None]"


def fk(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """Pose of ``tool0`` in the base frame for joint values q (K, 6) or (6,): (K, 4, 4) or (4, 4)."""
    q = np.asarray(q, float)
    single = q.ndim == 1
    T = stack_product(None, joint_frames(robot, q)[:, 5], robot.flange_to_tool0)
    return T[0] if single else T


def fk_tcp(robot: RobotModel, q: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """TCP pose in the base frame: ``fk(q) @ tcp`` with ``tcp`` (4, 4) given in ``tool0``."""
    T = fk(robot, q)
    return T @ tcp if T.ndim == 2 else stack_product(None, T, tcp)


def fk_pinocchio(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """Reference FK through pinocchio (one configuration at a time; for checks, not hot paths)."""
    import pinocchio as pin

    q = np.atleast_2d(np.asarray(q, float))
    data = robot.pin_model.createData()
    out = np.empty((q.shape[0], 4, 4))
    for k, qk in enumerate(q):
        pin.framesForwardKinematics(robot.pin_model, data, qk)
        out[k] = data.oMf[robot.tool0_frame_id].homogeneous
    return out


# ---------------------------------------------------------------------------------------------
# Analytic inverse kinematics: ortho-parallel arm with spherical wrist (OPW)
# ---------------------------------------------------------------------------------------------
#
# Method: M. Brandstötter, A. Angerer, M. Hofbaur, "An analytical solution of the inverse
# kinematics problem of industrial serial manipulators with an ortho-parallel basis and a
# spherical wrist", Austrian Robotics Workshop 2014.
#
# The canonical OPW arm, at OPW angles θ = 0, stands straight up along the base z axis:
#
#   axis 1: base z through the origin
#   axis 2: ∥ y through (a1, ·, c1)        axis 3: ∥ y through (a1, ·, c1 + c2)
#   axis 4: ∥ z through (a1 + a2, b, ·)    wrist centre C = (a1 + a2, b, c1 + c2 + c3)
#   axis 5: ∥ y through C                   axis 6: ∥ z through C
#   end-effector frame E: identity orientation at C + c4·z
#
# with R_E = Rz(θ1)·Ry(θ2 + θ3)·Rz(θ4)·Ry(θ5)·Rz(θ6). Robot joint values q relate to OPW angles
# by θ_i = sign_i·q_i + offset_i, and tool0 = E·tool (a fixed transform, identity for the
# KR 210). Everything is derived from the RobotModel's chain by :func:`opw_parameters`.

import weakref  # noqa: E402  (kept beside the IK it serves)
from dataclasses import dataclass  # noqa: E402
from functools import cached_property  # noqa: E402

_TWO_PI = 2.0 * np.pi

#: Geometric tolerance of the OPW structure checks (m for distances, rad-ish for unit vectors).
OPW_STRUCTURE_TOL = 1e-9
#: |sin θ5| below which the wrist is treated as singular (A4 := 0 convention), see :func:`ik`.
WRIST_SINGULAR_TOL = 1e-12
#: Horizontal distance (m) of the wrist centre from the A1 axis below which the shoulder is
#: treated as singular (A1 := 0 convention), see :func:`ik`.
SHOULDER_SINGULAR_TOL = 1e-12
#: Relative slack for reach checks (cosines within 1 + this are clipped, beyond are unreachable).
_REACH_SLACK = 1e-12

_BRANCH_SHOULDER = ("front", "back")
_BRANCH_ELBOW = ("elbow-up", "elbow-down")
_BRANCH_WRIST = ("no-flip", "flip")


@dataclass(frozen=True, eq=False)
class OpwParameters:
    """OPW description of a robot, derived from its chain by :func:`opw_parameters`.

    Attributes:
        a1: offset of axis 2 from axis 1, along the arm plane's x, m.
        a2: offset of axis 4 from axis 3 (perpendicular to the forearm), m.
        b: lateral offset of the forearm plane from axis 1 (along axis 2), m.
        c1: height of axis 2 above the base origin, m.
        c2: upper arm length (axis 2 to axis 3), m (> 0).
        c3: forearm length (axis 3 to the wrist centre, along axis 4), m (> 0).
        c4: wrist centre to the end-effector frame E, along axis 6, m.
        sign: (6,) ±1.0, OPW angle θ_i = sign_i·q_i + offset_i.
        offset: (6,) rad, OPW angle at q = 0.
        tool: (4, 4) pose of ``tool0`` in the OPW end-effector frame E (identity when tool0 sits
            on axis 6 with z along it).
    """

    a1: float
    a2: float
    b: float
    c1: float
    c2: float
    c3: float
    c4: float
    sign: np.ndarray
    offset: np.ndarray
    tool: np.ndarray

    @cached_property
    def tool_inv(self) -> np.ndarray:
        """(4, 4) pose of E in ``tool0`` (computed once: every IK call uses it)."""
        inv = _inv_transform(self.tool)
        inv.setflags(write=False)
        return inv

    def to_opw(self, q: np.ndarray) -> np.ndarray:
        """OPW angles θ (rad) of robot joint values q (…, 6) rad."""
        return np.asarray(q, float) * self.sign + self.offset

    def from_opw(self, theta: np.ndarray) -> np.ndarray:
        """Robot joint values q (rad, not wrapped) of OPW angles θ (…, 6) rad."""
        return (np.asarray(theta, float) - self.offset) * self.sign


def _inv_transform(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def reach_bound(robot: RobotModel, tcp: np.ndarray | None = None) -> float:
    """An upper bound (m) on how far from the robot's base origin ``tool0`` (or the TCP ``tcp``,
    (4, 4) in ``tool0``) can be, in any configuration: the sum of the lengths of the fixed
    offsets between the joint frames (triangle inequality; rotations do not change lengths).
    Loose (the KR 210 R2700 extra: 3.6 m against its 2.7 m wrist reach) but certain: a point
    farther than this is out of reach whatever the joints."""
    r = float(np.linalg.norm(robot.joint_origins[:, :3, 3], axis=1).sum())
    r += float(np.linalg.norm(robot.flange_to_tool0[:3, 3]))
    if tcp is not None:
        r += float(np.linalg.norm(np.asarray(tcp, float)[:3, 3]))
    return r


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to (−π, π] (rad)."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), _TWO_PI)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _line_distance(p: np.ndarray, w: np.ndarray, x: np.ndarray) -> float:
    """Distance (m) of point x from the line through p along unit w."""
    d = x - p
    return float(np.linalg.norm(d - (d @ w) * w))


def _closest_point_on_line(p1: np.ndarray, w1: np.ndarray, p2: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """Point on line 1 closest to line 2 (lines not parallel)."""
    # minimise |p1 + s w1 − p2 − t w2|
    d = p1 - p2
    b = w1 @ w2
    den = 1.0 - b * b
    s = (b * (w2 @ d) - (w1 @ d)) / den
    return p1 + s * w1


_OPW_CACHE: "weakref.WeakKeyDictionary[RobotModel, OpwParameters]" = weakref.WeakKeyDictionary()
_AXES_CACHE = weakref.WeakKeyDictionary()


def opw_parameters(robot: RobotModel) -> OpwParameters:
    """OPW parameters of ``robot`` derived from its chain at q = 0 (cached per RobotModel).

    The joint axes (lines in the base frame at q = 0) are matched to those of the canonical OPW
    arm at the OPW angles θ⁰ = offset; matching all six axis lines makes both chains' forward
    kinematics identical (product of exponentials), and the fixed remainder from E to tool0 is
    ``tool``. Conventions removing the ambiguities: axis 1 is the base z axis (sign_1 = ±1 is its
    direction); a1 ≥ 0 (else the smallest |offset_1|); c3 > 0 (sign_4 makes axis 4 point from the
    elbow to the wrist centre); the smallest |offset_4|; c4 ≥ 0 (sign_6 makes axis 6 point from
    the wrist centre to tool0); offset_6 puts E's x/y as close as possible to tool0's.

    Raises:
        ValueError: the chain is not ortho-parallel with a spherical wrist (axis 1 not the base
            z axis, axis 2 not perpendicular to it, axes 2 ∥ 3, axis 4 ⟂ 3, axes 4, 5, 6
            intersecting pairwise perpendicular, c2, c3 > 0), with the failed condition named.
    """
    try:
        return _OPW_CACHE[robot]
    except KeyError:
        pass
    p = _derive_opw(robot)
    _OPW_CACHE[robot] = p
    return p


def _derive_opw(robot: RobotModel) -> OpwParameters:
    tol = OPW_STRUCTURE_TOL
    name = robot.name

    def fail(msg: str) -> None:
        raise ValueError(f"robot '{name}' is not an ortho-parallel arm with spherical wrist: {msg}")

    # joint frames at q = 0 in the base frame
    T = np.eye(4)
    P, W = [], []
    for i in range(6):
        T = T @ robot.joint_origins[i]
        a = np.asarray(robot.joint_axes[i], float)
        a = a / np.linalg.norm(a)
        P.append(T[:3, 3].copy())
        W.append(T[:3, :3] @ a)
    T_tool0 = T @ robot.flange_to_tool0
    p1, p2, p3, p4, p5, p6 = P
    w1, w2, w3, w4, w5, w6 = W
    ez = np.array([0.0, 0.0, 1.0])

    # axis 1: the base z axis
    if np.linalg.norm(np.cross(w1, ez)) > tol or np.hypot(p1[0], p1[1]) > tol:
        fail("axis 1 must be the base z axis")
    s1 = float(np.sign(w1 @ ez))

    # axis 2 ⟂ axis 1; frame 1 (the arm plane at θ1) has y along ±axis 2
    if abs(w2 @ ez) > tol:
        fail("axis 2 must be perpendicular to axis 1")
    if np.linalg.norm(np.cross(w2, w3)) > tol:
        fail("axes 2 and 3 must be parallel")

    def frame1(s2: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        ey = s2 * w2
        ex = np.cross(ey, ez)
        return ex, ey, float(np.arctan2(-ey[0], ey[1])), float(p2 @ ex)

    cands = [frame1(1.0), frame1(-1.0)]
    if abs(cands[0][3]) > tol:
        s2 = 1.0 if cands[0][3] > 0 else -1.0  # a1 > 0
    else:
        s2 = 1.0 if abs(cands[0][2]) <= abs(cands[1][2]) else -1.0
    ex1, ey1, th1, a1 = frame1(s2)
    c1 = float(p2 @ ez)

    # axis 3: upper arm in the x1/z plane
    d23 = p3 - p2
    u = np.array([d23 @ ex1, d23 @ ez])
    c2 = float(np.hypot(*u))
    if c2 <= tol:
        fail("axes 2 and 3 must be apart (c2 > 0)")
    th2 = float(np.arctan2(u[0], u[1]))
    s3 = float(np.sign(w3 @ ey1))

    # wrist: axes 4, 5, 6 intersect in C, pairwise perpendicular
    if abs(w4 @ ey1) > tol:
        fail("axis 4 must be perpendicular to axis 3")
    if abs(w4 @ w5) > tol or abs(w5 @ w6) > tol:
        fail("wrist axes 4 ⟂ 5 and 5 ⟂ 6 required")
    C = _closest_point_on_line(p4, w4, p5, w5)
    if _line_distance(p5, w5, C) > tol or _line_distance(p6, w6, C) > tol:
        fail("wrist axes 4, 5, 6 must intersect in one point")
    s4 = 1.0 if (C - p3) @ w4 >= 0 else -1.0
    f = s4 * w4  # forearm direction, elbow → C
    phi = float(np.arctan2(f @ ex1, f @ ez))
    th3 = phi - th2
    xc = np.cross(ey1, f)
    a2 = float((C - p3) @ xc)
    c3 = float((C - p3) @ f)
    b = float(C @ ey1)
    if c3 <= tol:
        fail("the wrist centre must lie ahead of the elbow along axis 4 (c3 > 0)")

    # axis 5 = ±Rc·Rz(θ4)·y, with Rc = [xc, ey1, f]
    Rc = np.column_stack([xc, ey1, f])
    w5c = Rc.T @ w5  # = s5·(−sin θ4, cos θ4, 0)
    th4 = float(np.arctan2(-w5c[0], w5c[1]))
    s5 = 1.0
    if abs(th4) > np.pi / 2:
        th4 = float(wrap_angle(np.asarray(th4 + np.pi)))
        s5 = -1.0
    R4 = Rc @ _rot_z(th4)
    # axis 6 = ±R4·Ry(θ5)·z
    d6 = T_tool0[:3, 3] - C
    s6 = 1.0 if d6 @ w6 > tol else (-1.0 if d6 @ w6 < -tol else (1.0 if T_tool0[:3, 2] @ w6 >= 0 else -1.0))
    e6 = s6 * w6
    e6_4 = R4.T @ e6
    th5 = float(np.arctan2(e6_4[0], e6_4[2]))
    c4 = float(d6 @ e6)
    Rpre = R4 @ _rot_y(th5)
    M = Rpre.T @ T_tool0[:3, :3]
    th6 = float(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1]))

    RE = Rpre @ _rot_z(th6)
    TE = np.eye(4)
    TE[:3, :3] = RE
    TE[:3, 3] = C + c4 * RE[:, 2]
    tool = _inv_transform(TE) @ T_tool0
    tool[np.abs(tool) < 1e-15] = 0.0

    params = OpwParameters(
        a1=a1,
        a2=a2,
        b=b,
        c1=c1,
        c2=c2,
        c3=c3,
        c4=c4,
        sign=np.array([s1, s2, s3, s4, s5, s6]),
        offset=np.array([th1, th2, th3, th4, th5, th6]) + 0.0,  # no −0.0
        tool=tool,
    )
    for arr in (params.sign, params.offset, params.tool):
        arr.setflags(write=False)

    # self-check against the chain's own forward kinematics
    rng = np.random.default_rng(0)
    qs = rng.uniform(-np.pi, np.pi, size=(16, 6))
    err = np.abs(opw_fk(params, qs) - fk(robot, qs)).max()
    if not err < 1e-9:
        fail(f"OPW model does not reproduce the chain's FK (max error {err:.3g})")
    return params


def opw_fk(params: OpwParameters, q: np.ndarray) -> np.ndarray:
    """Forward kinematics through the OPW model: tool0 poses (K, 4, 4) (or (4, 4)) in the base
    frame for robot joint values q (K, 6) (or (6,)), rad. Independent of :func:`fk`."""
    q = np.asarray(q, float)
    single = q.ndim == 1
    th = params.to_opw(np.atleast_2d(q))
    t1, t2, t3, t4, t5, t6 = th.T
    phi = t2 + t3
    c1_, s1_ = np.cos(t1), np.sin(t1)
    cp, sp = np.cos(phi), np.sin(phi)
    x1 = params.a1 + params.c2 * np.sin(t2) + params.c3 * sp + params.a2 * cp
    z = params.c1 + params.c2 * np.cos(t2) + params.c3 * cp - params.a2 * sp
    Cw = np.stack([c1_ * x1 - s1_ * params.b, s1_ * x1 + c1_ * params.b, z], axis=-1)
    ez, ey = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    R = (
        axis_angle_matrices(ez, t1)
        @ axis_angle_matrices(ey, phi)
        @ axis_angle_matrices(ez, t4)
        @ axis_angle_matrices(ey, t5)
        @ axis_angle_matrices(ez, t6)
    )
    TE = np.zeros((q.shape[0] if not single else 1, 4, 4))
    TE[:, :3, :3] = R
    TE[:, :3, 3] = Cw + params.c4 * R[:, :, 2]
    TE[:, 3, 3] = 1.0
    T = TE @ params.tool
    return T[0] if single else T


def _as_poses(poses: np.ndarray) -> np.ndarray:
    P = np.asarray(poses, float)
    if P.shape == (4, 4):
        P = P[None]
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (K, 4, 4) or (4, 4), got {P.shape}")
    return P


def _ik_solve(
    prm: "OpwParameters", P: np.ndarray, sh: list[int], el: list[int], wr: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """OPW solutions for the selected shoulder/elbow/wrist branch indices: q (K, S, E, W, 6)
    wrapped robot joint values and valid (K, S, E, W); see :func:`ik`."""
    TE = stack_product(None, P, prm.tool_inv)
    R = TE[:, :3, :3]
    Cw = TE[:, :3, 3] - prm.c4 * R[:, :, 2]  # wrist centre (K, 3)
    a1, a2, b, c1, c2, c3 = prm.a1, prm.a2, prm.b, prm.c1, prm.c2, prm.c3
    k2 = a2 * a2 + c3 * c3
    k = np.sqrt(k2)
    psi3 = np.arctan2(a2, c3)

    # --- shoulder: θ1 for front (x1 = +ρ) and back (x1 = −ρ)
    r2 = Cw[:, 0] ** 2 + Cw[:, 1] ** 2
    rho2 = r2 - b * b
    ok_rho = rho2 >= -_REACH_SLACK * max(b * b, 1.0)
    rho = np.sqrt(np.clip(rho2, 0.0, None))
    shoulder_sing = np.sqrt(r2) < SHOULDER_SINGULAR_TOL
    th1_ref = prm.offset[0]  # A1 = 0
    gamma = np.where(shoulder_sing, th1_ref + np.arctan2(b, rho), np.arctan2(Cw[:, 1], Cw[:, 0]))
    th1_f = gamma - np.arctan2(b, rho)
    th1_b = gamma + np.arctan2(b, rho) - np.pi
    x1 = np.stack([rho, -rho], axis=1)[:, sh]  # (K, S) shoulder s
    th1 = np.stack([th1_f, th1_b], axis=1)[:, sh]

    # --- elbow: planar two-link from axis 2 at (a1, c1) to C at (x1, z)
    dx = x1 - a1
    dz = (Cw[:, 2] - c1)[:, None]
    d2 = dx * dx + dz * dz
    cb = (d2 - c2 * c2 - k2) / (2.0 * c2 * k)
    ok_reach = np.abs(cb) <= 1.0 + _REACH_SLACK
    beta0 = np.arccos(np.clip(cb, -1.0, 1.0))  # (K, 2) ≥ 0
    # elbow-up is β > 0 in front, β < 0 at the back
    esign = np.array([[1.0, -1.0], [-1.0, 1.0]])[np.ix_(sh, el)]  # [shoulder, elbow]
    beta = beta0[:, :, None] * esign[None]  # (K, S, E)
    th2 = np.arctan2(dx, dz)[:, :, None] - np.arctan2(k * np.sin(beta), c2 + k * np.cos(beta))
    th3 = beta - psi3
    phi = th2 + th3  # (K, 2, 2)
    th1e = np.broadcast_to(th1[:, :, None], phi.shape)

    # --- wrist: Rw = Rc^T R = Rz(θ4) Ry(θ5) Rz(θ6) (ZYZ)
    ct1, st1 = np.cos(th1e), np.sin(th1e)
    cp, sp = np.cos(phi), np.sin(phi)
    # Rc = Rz(θ1) Ry(φ); columns xc = (ct1 cp, st1 cp, −sp), yc = (−st1, ct1, 0),
    # zc = (ct1 sp, st1 sp, cp). Rw = Rcᵀ R, of which columns 0 and 2 are used: each entry
    # a dot product of a column of Rc with one of R, written out (a stacked 3×3 product made
    # one BLAS call per pose and branch, ~5 % of a course's instructions)
    Rb = R[:, None, None]  # (K, 1, 1, 3, 3) against the branches (K, S, E)
    xc0, xc1 = ct1 * cp, st1 * cp
    zc0, zc1 = ct1 * sp, st1 * sp

    def rw(col: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r0, r1, r2 = Rb[..., 0, col], Rb[..., 1, col], Rb[..., 2, col]
        return xc0 * r0 + xc1 * r1 - sp * r2, ct1 * r1 - st1 * r0, zc0 * r0 + zc1 * r1 + cp * r2

    r00, r10, r20 = rw(0)
    r02, r12, r22 = rw(2)
    s5 = np.hypot(r02, r12)
    th5 = np.arctan2(s5, r22)  # ∈ [0, π]
    wrist_sing = s5 < WRIST_SINGULAR_TOL
    th4_ref = prm.offset[3]  # A4 = 0
    th4 = np.where(wrist_sing, th4_ref, np.arctan2(r12, r02))
    # θ6 from the remainder Ry(−θ5) Rz(−θ4) Rw = Rz(θ6): consistent even when θ4 is ill-conditioned
    c4_, s4_ = np.cos(th4), np.sin(th4)
    c5_, s5_ = np.cos(th5), np.sin(th5)
    # first column of Ry(−θ5)·Rz(−θ4)·Rw = Rz(θ6) gives (cos θ6, sin θ6, 0)
    # Rz(−θ4)·col0
    v0 = c4_ * r00 + s4_ * r10
    v1 = -s4_ * r00 + c4_ * r10
    # Ry(−θ5)·v: x' = c5 v0 − s5 v2
    m00 = c5_ * v0 - s5_ * r20
    m10 = v1
    th6 = np.arctan2(m10, m00)

    # --- assemble (K, S shoulder, E elbow, W wrist, 6)
    theta = np.empty(phi.shape + (len(wr), 6))
    theta[..., 0] = th1e[..., None]
    theta[..., 1] = th2[..., None]
    theta[..., 2] = th3[..., None]
    for i, w in enumerate(wr):
        theta[..., i, 3] = th4 + np.pi * w
        theta[..., i, 4] = -th5 if w else th5
        theta[..., i, 5] = th6 + np.pi * w
    q = wrap_angle(prm.from_opw(theta))
    valid = np.broadcast_to((ok_rho[:, None] & ok_reach)[:, :, None, None], theta.shape[:-1])
    valid = valid & np.all(np.isfinite(q), axis=-1)
    q = np.where(valid[..., None], q, 0.0)
    return q, valid


def ik(robot: RobotModel, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All eight analytic IK solutions of tool0 poses (OPW method), vectorised.

    Args:
        robot: an ortho-parallel arm with spherical wrist (see :func:`opw_parameters`).
        poses: (K, 4, 4) or (4, 4) poses of ``tool0`` in the robot base frame, m.

    Returns:
        ``(q, valid)``: q (K, 8, 6) robot joint values in rad, wrapped to (−π, π], branch b at
        ``q[:, b]`` (numbering of :func:`branch_label`); valid (K, 8) True where the branch
        exists (wrist centre reachable, finite result). Joint limits are NOT applied (see
        :func:`ik_all`). Invalid entries of q are 0.

    Singularities (finite values, pose still reproduced):
        * wrist (|sin θ5| < ``WRIST_SINGULAR_TOL``, A5 = 0 on the KR 210): only A4 + A6 (or
          A4 − A6) is determined; A4 is set to 0 on the no-flip branches (±π on the flip
          branches) and A6 takes the rest.
        * shoulder (wrist centre within ``SHOULDER_SINGULAR_TOL`` of the A1 axis): A1 is set
          to 0 on the front branches (the back branches are A1 + π).
    """
    P = _as_poses(poses)
    q, valid = _ik_solve(opw_parameters(robot), P, [0, 1], [0, 1], [0, 1])
    K = P.shape[0]
    return q.reshape(K, 8, 6), valid.reshape(K, 8)


def ik_branch(robot: RobotModel, poses: np.ndarray, branch: int) -> tuple[np.ndarray, np.ndarray]:
    """The IK solution of one branch (numbering of :func:`branch_label`) for each pose.

    Same values as ``ik(robot, poses)[:, branch]`` at an eighth of the cost (the planner's
    per-tick IK on a known branch). Returns q (K, 6) wrapped to (−π, π] and valid (K,).
    """
    P = _as_poses(poses)
    s, e, w = branch >> 2, (branch >> 1) & 1, branch & 1
    q, valid = _ik_solve(opw_parameters(robot), P, [s], [e], [w])
    return q.reshape(-1, 6), valid.reshape(-1)


def branch_label(i: int) -> str:
    """Human label of OPW branch ``i`` (0..7), e.g. ``"front/elbow-up/no-flip"``.

    Numbering ``i = 4·shoulder + 2·elbow + wrist``: shoulder 0 front (wrist centre in front of
    the A1 axis, on the side of the arm's a1 offset; KUKA status bit 0 clear), 1 back
    (overhead); elbow 0 up, 1 down (elbow above/below the shoulder–wrist line in the arm
    plane); wrist 0 no-flip (OPW θ5 ≥ 0, i.e. A5 ≥ 0 on the KR 210; KUKA status bit 2 clear),
    1 flip.
    """
    i = int(i)
    if not 0 <= i < 8:
        raise ValueError(f"branch index must be 0..7, got {i}")
    return f"{_BRANCH_SHOULDER[i >> 2]}/{_BRANCH_ELBOW[(i >> 1) & 1]}/{_BRANCH_WRIST[i & 1]}"


def branch_of(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """OPW branch index 0..7 (see :func:`branch_label`) of joint values q (…, 6), rad: int array (…).

    Exactly at a singularity (wrist centre on the A1 axis, stretched/folded elbow, θ5 = 0) the
    branches coincide; the index is then the one with the lower bit (front, up, no-flip).
    """
    prm = opw_parameters(robot)
    th = prm.to_opw(q)
    t2, t3, t5 = th[..., 1], th[..., 2], th[..., 4]
    psi3 = np.arctan2(prm.a2, prm.c3)
    k = np.hypot(prm.a2, prm.c3)
    beta = wrap_angle(t3 + psi3)
    x1 = prm.a1 + prm.c2 * np.sin(t2) + k * np.sin(t2 + beta)
    back = x1 < 0.0
    up = np.where(back, np.sin(beta) <= 0.0, np.sin(beta) >= 0.0)
    flip = np.sin(t5) < 0.0
    return (4 * back + 2 * (~up) + flip).astype(int)


#: Joint values up to this far (rad) outside the limits are accepted by :func:`ik_all` and clipped
#: onto the limit (IK round-off for configurations lying exactly on a limit).
LIMIT_TOL = 1e-10


def _variant_shifts(lower: float, upper: float) -> np.ndarray:
    """Multiples n of 2π such that (−π, π] + 2πn meets [lower, upper]."""
    n_lo = int(np.ceil((lower - np.pi) / _TWO_PI - 1e-12))
    n_hi = int(np.floor((upper + np.pi) / _TWO_PI + 1e-12))
    return np.arange(n_lo, n_hi + 1)


def _shift_table(robot: RobotModel) -> list[np.ndarray]:
    """Per joint, :func:`_variant_shifts` of its limits (cached per robot, read-only arrays)."""
    table = _SHIFT_CACHE.get(robot)
    if table is None:
        table = [_variant_shifts(robot.lower[j], robot.upper[j]) for j in range(6)]
        for n in table:
            n.setflags(write=False)
        _SHIFT_CACHE[robot] = table
    return table


_SHIFT_CACHE: "weakref.WeakKeyDictionary[RobotModel, list[np.ndarray]]" = weakref.WeakKeyDictionary()


def ik_variant_counts(robot: RobotModel, limits: bool = True, limit_tol: float = LIMIT_TOL) -> np.ndarray:
    """Per joint, the number of 2π variants slots :func:`ik_all` keeps: (6,) int.

    With limits: the most variants q + 2πn that can lie inside [lower, upper] at once
    (⌊range/2π⌋ + 1, at most the candidate count); without: all candidates n. Cached per robot
    (read-only array).
    """
    per_robot = _VARIANT_CACHE.get(robot)
    if per_robot is None:
        per_robot = _VARIANT_CACHE.setdefault(robot, {})
    key = (limits, limit_tol)
    if key not in per_robot:
        per_robot[key] = _variant_counts(robot, limits, limit_tol)
    return per_robot[key]


_VARIANT_CACHE: "weakref.WeakKeyDictionary[RobotModel, dict]" = weakref.WeakKeyDictionary()


def _variant_counts(robot: RobotModel, limits: bool, limit_tol: float) -> np.ndarray:
    out = np.empty(6, int)
    for j in range(6):
        n = len(_variant_shifts(robot.lower[j], robot.upper[j]))
        if limits:
            n = min(n, int(np.floor((robot.upper[j] - robot.lower[j] + 2 * limit_tol) / _TWO_PI)) + 1)
        out[j] = n
    out.setflags(write=False)
    return out


def ik_all(
    robot: RobotModel, poses: np.ndarray, limits: bool = True, limit_tol: float = LIMIT_TOL
) -> tuple[np.ndarray, np.ndarray]:
    """All IK solutions including the ±2π variants of the joints, vectorised.

    Each of the 8 branches of :func:`ik` is expanded over per-joint variants q_j + 2πn. With
    ``limits=True`` only variants inside [lower, upper] are kept: joint j gets m_j slots
    (:func:`ik_variant_counts`: the most that can be inside at once, 2 for A1 (±185°), A4, A6
    (±350°) of the KR 210, else 1), filled with its in-limit candidates in ascending order.
    With ``limits=False`` every candidate n whose (−π, π] + 2πn window meets the limits is kept
    (3 for A1/A4/A6 of the KR 210) and limits are not checked.

    Args:
        robot: OPW robot.
        poses: (K, 4, 4) or (4, 4) tool0 poses in the base frame, m.
        limits: keep only solutions inside the position limits.
        limit_tol: rad; candidates up to this far outside a limit count as inside and are
            clipped onto it (so returned valid solutions are always within the limits).

    Returns:
        ``(q, valid)``: q (K, M, 6) rad with fixed ``M = 8·∏ m_j`` (64 for the KR 210 with
        limits, 216 without), slot m on branch ``m // (M // 8)``; valid (K, M) True for existing
        (and, with limits, inside-limit) solutions. Invalid slots hold 0.
    """
    q8, v8 = ik(robot, poses)  # (K, 8, 6), (K, 8)
    K = q8.shape[0]
    m = ik_variant_counts(robot, limits, limit_tol)
    along = None  # the (K, 8) index arrays of np.take_along_axis on the last axis, made once
    per_joint_q, per_joint_v = [], []
    for j, n in enumerate(_shift_table(robot)):
        cand = q8[..., j, None] + _TWO_PI * n  # (K, 8, n)
        if limits:
            lo, hi = robot.lower[j], robot.upper[j]
            inside = (cand >= lo - limit_tol) & (cand <= hi + limit_tol)
            if len(n) == 1:  # one candidate, one slot: nothing to order
                per_joint_q.append(np.clip(cand, lo, hi))
                per_joint_v.append(inside)
                continue
            order = np.argsort(~inside, axis=-1, kind="stable")[..., : m[j]]
            if along is None:
                along = (np.arange(K)[:, None, None], np.arange(8)[None, :, None])
            per_joint_q.append(np.clip(cand[along + (order,)], lo, hi))
            per_joint_v.append(inside[along + (order,)])
        else:
            per_joint_q.append(cand)
            per_joint_v.append(np.ones(cand.shape, bool))
    # Cartesian product over the joints' slots: (K, 8, m1, ..., m6)
    shape = (K, 8) + tuple(int(x) for x in m)
    q_all = np.empty(shape + (6,))
    v_all = np.broadcast_to(v8.reshape((K, 8) + (1,) * 6), shape).copy()
    for j in range(6):
        idx = [slice(None), slice(None)] + [None] * 6
        idx[2 + j] = slice(None)
        q_all[..., j] = per_joint_q[j][tuple(idx)]
        v_all &= per_joint_v[j][tuple(idx)]
    M = 8 * int(np.prod(m))
    q_all = q_all.reshape(K, M, 6)
    v_all = v_all.reshape(K, M)
    q_all[~v_all] = 0.0
    return q_all, v_all
