"""Robot description: URDF → pinocchio model plus the joint limits LayLa plans within.

A :class:`RobotModel` is a constant description (as pinocchio's ``Model``): joint names,
position/velocity/acceleration/jerk limits and the kinematic chain as arrays. Algorithms
(forward/inverse kinematics, limit checks) are free functions in other modules that take it as
an argument. Joint values are the robot controller's own axis values (KUKA A1..A6), in radians.

Other arms are added by shipping their URDF in ``layla_planner/data/robots/`` (serial 6R chain,
revolute joints, a ``tool0`` frame) and naming it in the cell configuration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    import pinocchio as pin

# numpy (like pinocchio) is imported in the functions that use it: a client that only reads a
# cell file (`layla abort`) starts without it.

#: The controller's names of the six axes, base to wrist (joint values are theirs: KUKA A1..A6).
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")

#: Robot shipped with LayLa and used when a cell names no other.
DEFAULT_ROBOT = "kr210_r2700_extra"


@dataclass(frozen=True, eq=False)
class RobotModel:
    """Kinematic description of a serial 6-axis arm (SI units, base frame of the robot).

    Attributes:
        name: robot identifier (URDF file stem).
        joint_names: URDF joint names of the six axes, base to wrist.
        lower, upper: software position limits, rad, shape (6,).
        vel_max: axis speed limits, rad/s, shape (6,).
        acc_max: acceleration limits, rad/s², shape (6,).
        jerk_max: jerk limits, rad/s³, shape (6,).
        joint_origins: (6, 4, 4) placement of each joint frame in its parent joint frame
            (the parent of joint 1 is the base frame), at zero joint angle.
        joint_axes: (6, 3) unit rotation axis of each joint in its own frame.
        flange_to_tool0: (4, 4) fixed transform from the last joint frame to ``tool0``.
        pin_model: the pinocchio model built from the same URDF (reference FK, Jacobians).
        tool0_frame_id: pinocchio frame index of ``tool0``.
        urdf_path: where the description was read from.
    """

    name: str
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    vel_max: np.ndarray
    acc_max: np.ndarray
    jerk_max: np.ndarray
    joint_origins: np.ndarray
    joint_axes: np.ndarray
    flange_to_tool0: np.ndarray
    pin_model: pin.Model = field(repr=False)
    tool0_frame_id: int
    urdf_path: Path

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def with_dynamic_limits(self, acc_max: np.ndarray | float, jerk_max: np.ndarray | float) -> "RobotModel":
        """A copy with other acceleration (rad/s²) and jerk (rad/s³) limits."""
        import numpy as np

        acc = np.broadcast_to(np.asarray(acc_max, float), (self.dof,)).copy()
        jerk = np.broadcast_to(np.asarray(jerk_max, float), (self.dof,)).copy()
        return RobotModel(**{**self.__dict__, "acc_max": acc, "jerk_max": jerk})

    def within_limits(self, q: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean mask (…,) of configurations q (…, 6) inside the position limits ± tol (rad)."""
        import numpy as np

        q = np.asarray(q)
        return np.all((q >= self.lower - tol) & (q <= self.upper + tol), axis=-1)


def urdf_path_for(name: str) -> Path:
    """Path of a robot URDF shipped in the package data, or ``name`` itself if it is a file."""
    from importlib import resources  # not at import: the cell module (every CLI command) imports this one

    p = Path(name)
    if p.suffix == ".urdf" and p.exists():
        return p
    ref = resources.files("layla_planner") / "data" / "robots" / f"{name}.urdf"
    path = Path(str(ref))
    if not path.exists():
        shipped = sorted(
            x.name.removesuffix(".urdf")
            for x in (resources.files("layla_planner") / "data" / "robots").iterdir()
            if x.name.endswith(".urdf")
        )
        raise FileNotFoundError(f"robot '{name}' not found; shipped robots: {', '.join(shipped)}")
    return path


def _se3_to_matrix(m: pin.SE3) -> np.ndarray:
    import numpy as np

    return np.asarray(m.homogeneous, dtype=float).copy()


def load_robot(
    name: str = DEFAULT_ROBOT, acc_max: float | np.ndarray = 2.0, jerk_max: float | np.ndarray = 20.0
) -> RobotModel:
    """Build the :class:`RobotModel` of a shipped robot (or URDF path).

    Args:
        name: URDF stem in the package data, or a path to a ``.urdf`` file.
        acc_max: joint acceleration limit(s), rad/s² (URDF has none).
        jerk_max: joint jerk limit(s), rad/s³.
    """
    base = _load_cached(str(urdf_path_for(name)))
    return base.with_dynamic_limits(acc_max, jerk_max)


@lru_cache(maxsize=8)
def _load_cached(path: str) -> RobotModel:
    import numpy as np
    import pinocchio as pin

    model = pin.buildModelFromUrdf(path)
    names = tuple(model.names[1:])  # names[0] is 'universe'
    if model.nq != 6 or len(names) != 6:
        raise ValueError(f"{path}: LayLa needs a 6-axis serial arm, found {model.nq} joint variables")
    origins = np.stack([_se3_to_matrix(model.jointPlacements[i]) for i in range(1, 7)])
    axes = np.zeros((6, 3))
    for i in range(1, 7):
        j = model.joints[i]
        sc = j.shortname()
        if sc.startswith("JointModelRevoluteUnaligned"):
            axes[i - 1] = np.asarray(j.extract().axis)
        elif sc.startswith("JointModelR"):
            # JointModelRX/RY/RZ; the URDF sign of the axis is folded into pinocchio's
            # RevoluteUnaligned, so aligned joints always have a positive unit axis.
            axes[i - 1, "XYZ".index(sc[-1])] = 1.0
        else:
            raise ValueError(f"{path}: joint {names[i - 1]} is {sc}, LayLa needs revolute joints")
        if model.parents[i] != i - 1:
            raise ValueError(f"{path}: joints are not a serial chain")
    if not model.existFrame("tool0"):
        raise ValueError(f"{path}: the URDF has no 'tool0' frame")
    fid = model.getFrameId("tool0")
    frame = model.frames[fid]
    if frame.parentJoint != 6:
        raise ValueError(f"{path}: 'tool0' must be attached to the last joint")
    return RobotModel(
        name=Path(path).stem,
        joint_names=names,
        lower=np.asarray(model.lowerPositionLimit, float).copy(),
        upper=np.asarray(model.upperPositionLimit, float).copy(),
        vel_max=np.asarray(model.velocityLimit, float).copy(),
        acc_max=np.full(6, 2.0),
        jerk_max=np.full(6, 20.0),
        joint_origins=origins,
        joint_axes=axes,
        flange_to_tool0=_se3_to_matrix(frame.placement),
        pin_model=model,
        tool0_frame_id=int(fid),
        urdf_path=Path(path),
    )
