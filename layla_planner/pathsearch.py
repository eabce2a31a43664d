"""Joint path of a course: dense graph search over all IK solutions (the Descartes-dense idea).

The tool path is sampled on a search grid; at every sample all analytic IK solutions inside the
joint limits (8 branches × the ±2π variants) are graph nodes. Edges join solutions of
consecutive samples; their cost is the weighted joint motion (weights 1/axis speed, i.e. an
estimate of the time the motion takes), edges with a joint step too large to be continuous are
absent, nodes close to the wrist singularity (A5 ≈ 0) are removed, and the start node pays its
weighted distance from the home configuration. A dynamic-programming pass finds the cheapest
path; the chosen branch and 2π variants then give q(s) on any finer grid by exact IK.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from .kinematics import branch_label, ik, ik_all, ik_branch, ik_variant_counts
from .robot import RobotModel

#: Nodes with |A5| below this are too close to the wrist singularity (rad).
WRIST_MIN = np.radians(5.0)
#: Largest joint step between consecutive search samples that still counts as continuous (rad).
MAX_SEARCH_STEP = 1.2
#: Largest joint step between consecutive fine samples (rad).
MAX_FINE_STEP = 0.1


class Failure(enum.StrEnum):
    """The kind of a :class:`PlanningError`: what a report groups and a program branches on (its
    ``reason`` is the headline for people, with the figures of this course)."""

    UNREACHABLE = "unreachable"  # a pose has no IK solution
    JOINT_LIMIT = "joint limit"  # the path leaves an axis range
    NO_JOINT_PATH = "no joint path"  # solutions exist, but no continuous path through them
    SPEED = "laydown speed"  # the requested speed is out of range
    EXPORT_DEFECT = "export defect"  # the design export is flawed (columns sorted, mirrored, …)
    SHORT_COURSE = "short course"  # shorter than process.min_course_length
    OFF_MOLD = "off the mold"  # the waypoints lie too far from the mold surface
    FIT = "fit"  # the centerline cannot be fitted
    SHAPE = "course shape"  # too jagged, turns or bends too tightly
    MOLD = "mold"  # concave under the roller, or the lifts do not clear it
    TIME_LAW = "time law"  # no speed ramp or time law within the joint limits
    COLLISION = "collision"  # a robot or tool body hits the cell
    BAD_FILE = "bad laminate file"  # the file changed after it was checked
    INTERNAL = "internal error"  # a planner bug


#: Failures that mean the placement is out of the robot's reach or joint limits (not the course's shape).
REACH_FAILURES = frozenset({Failure.UNREACHABLE, Failure.JOINT_LIMIT, Failure.NO_JOINT_PATH})


class PlanningError(ValueError):
    """A course that cannot be planned; the message names the course, the sample and why.

    ``kind`` is the :class:`Failure`; ``reason`` the headline; ``index`` and ``s`` the sample and
    its arc length (m) where known; ``detail`` the figures and the advice."""

    def __init__(
        self,
        course: str,
        reason: str,
        index: int | None = None,
        s: float | None = None,
        detail: str = "",
        *,
        kind: Failure,
    ) -> None:
        self.course, self.reason, self.index, self.s, self.detail = course, reason, index, s, detail
        self.kind = Failure(kind)
        super().__init__(f"{course}: {self.what}")

    @property
    def what(self) -> str:
        """The message without the course's name: the reason, where and the detail."""
        return f"{self.reason}{self.where}{': ' + self.detail if self.detail else ''}"

    @property
    def where(self) -> str:
        """`` at sample K (arc length S mm)`` where the sample is known, else empty."""
        if self.index is None:
            return ""
        return f" at sample {self.index}" + (f" (arc length {self.s * 1e3:.1f} mm)" if self.s is not None else "")

    def __reduce__(self):  # picklable across process pools
        return (_planning_error, (self.course, self.reason, self.index, self.s, self.detail, self.kind.value))


def _planning_error(course, reason, index, s, detail, kind) -> PlanningError:
    return PlanningError(course, reason, index, s, detail, kind=Failure(kind))


@dataclass(frozen=True)
class JointPath:
    """A continuous joint path q(s) of one course.

    Attributes:
        s: arc lengths of the samples, m (0 where the deposit starts).
        q: joint values (n, 6), rad, controller axis values.
        branch: OPW branch index (see :func:`layla_planner.kinematics.branch_label`).
        shifts: (6,) multiples of 2π applied to the IK solution of each joint.
    """

    s: np.ndarray
    q: np.ndarray
    branch: int
    shifts: np.ndarray

    @property
    def branch_name(self) -> str:
        return branch_label(self.branch)


def joint_weights(robot: RobotModel) -> np.ndarray:
    """Edge-cost weights (6,): seconds per radian at full axis speed."""
    return 1.0 / robot.vel_max


def _describe_unreachable(robot: RobotModel, pose: np.ndarray) -> str:
    """Why no in-limit, non-singular solution exists for one tool0 pose."""
    q8, v8 = ik(robot, pose[None])
    q8, v8 = q8[0], v8[0]
    if not v8.any():
        r = float(np.linalg.norm(pose[:3, 3]))
        return f"out of reach: no inverse kinematics solution (flange {r:.3f} m from the robot base)"
    qa, va = ik_all(robot, pose[None], limits=True)
    if not va.any():
        # the smallest violation over the existing branches (with the best 2π shift)
        best = None
        for b in np.flatnonzero(v8):
            q = q8[b]
            for j in range(6):
                cand = q[j] + 2 * np.pi * np.arange(-1, 2)
                viol = np.maximum(robot.lower[j] - cand, cand - robot.upper[j])
                k = int(np.argmin(viol))
                if viol[k] > 0 and (best is None or viol[k] < best[0]):
                    best = (viol[k], j, cand[k])
        if best is None:
            return "joint limits exceeded"
        _, j, val = best
        return (
            f"joint limit: A{j + 1} would be {np.degrees(val):.1f}° "
            f"(limits {np.degrees(robot.lower[j]):.0f}° … {np.degrees(robot.upper[j]):.0f}°)"
        )
    a5 = np.abs(qa[0][va[0], 4])
    return f"wrist singularity: |A5| would be {np.degrees(a5.max()):.1f}° (< {np.degrees(WRIST_MIN):.0f}°)"


def search(
    robot: RobotModel,
    poses: np.ndarray,
    s: np.ndarray,
    home: np.ndarray,
    course: str = "course",
    wrist_min: float = WRIST_MIN,
) -> JointPath:
    """Cheapest continuous joint path through tool0 poses (K, 4, 4) at arc lengths s (K,).

    Raises:
        PlanningError: a sample with no usable solution (with the reason), or no continuous path.
    """
    q, valid = ik_all(robot, poses, limits=True)  # (K, M, 6), (K, M)
    valid &= np.abs(q[..., 4]) >= wrist_min
    K, M, _ = q.shape
    dead = ~valid.any(axis=1)
    if dead.any():
        k = int(np.argmax(dead))
        raise PlanningError(
            course, "unreachable", k, float(s[k]), _describe_unreachable(robot, poses[k]), kind=Failure.UNREACHABLE
        )
    # only slots that are valid somewhere take part: keeps the graph small
    cols = np.flatnonzero(valid.any(axis=0))
    q = q[:, cols]
    valid = valid[:, cols]
    w = joint_weights(robot)
    inf = np.inf
    cost = np.where(valid[0], np.abs(q[0] - home) @ w, inf)
    back = np.empty((K - 1, len(cols)), dtype=np.int64)
    # all edge costs at once: (K-1, from, to)
    d = np.abs(q[1:, None, :, :] - q[:-1, :, None, :])
    edges = d @ w
    edges[(d > MAX_SEARCH_STEP).any(axis=3)] = inf
    for k in range(1, K):
        total = cost[:, None] + edges[k - 1]
        back[k - 1] = np.argmin(total, axis=0)
        cost = total[back[k - 1], np.arange(len(cols))]
        cost[~valid[k]] = inf
        if not np.isfinite(cost).any():
            raise PlanningError(
                course,
                "no continuous joint path",
                k,
                float(s[k]),
                "every solution would need a jump of a joint (branch change through a singularity)",
                kind=Failure.NO_JOINT_PATH,
            )
    idx = np.empty(K, dtype=np.int64)
    idx[-1] = int(np.argmin(cost))
    for k in range(K - 1, 0, -1):
        idx[k - 1] = back[k - 1, idx[k]]
    slots = cols[idx]
    per_branch = ik_all_slots_per_branch(robot)
    branches = slots // per_branch
    if np.any(branches != branches[0]):
        k = int(np.argmax(branches != branches[0]))
        raise PlanningError(
            course, "no continuous joint path", k, float(s[k]), "the path changes IK branch", kind=Failure.NO_JOINT_PATH
        )
    qpath = q[np.arange(K), idx]
    shifts = np.round((qpath[0] - _wrap(qpath[0])) / (2 * np.pi)).astype(int)
    return JointPath(s=np.asarray(s, float), q=qpath, branch=int(branches[0]), shifts=shifts)


def ik_all_slots_per_branch(robot: RobotModel) -> int:
    return int(np.prod(ik_variant_counts(robot, True)))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def follow(
    robot: RobotModel,
    poses: np.ndarray,
    s: np.ndarray,
    guide: JointPath,
    course: str = "course",
    max_step: float = MAX_FINE_STEP,
) -> np.ndarray:
    """Joint values (K, 6) on the guide's branch at tool0 poses (K, 4, 4), continuous with it.

    Each joint's 2π variant is the one nearest the guide path (interpolated at s), so the
    result is the exact IK of every pose on one continuous solution. Raises
    :class:`PlanningError` if a pose has no solution on the branch, leaves the limits or the
    path jumps.
    """
    q, ok = ik_branch(robot, poses, guide.branch)
    if not ok.all():
        k = int(np.argmin(ok))
        raise PlanningError(
            course, "unreachable", k, float(s[k]), _describe_unreachable(robot, poses[k]), kind=Failure.UNREACHABLE
        )
    # the guide's joint values at s (linear interpolation; only the 2π variant nearest them is taken)
    # (integers: np.minimum/np.maximum are np.clip's values without its argument handling)
    i = np.minimum(np.maximum(np.searchsorted(guide.s, s, side="right") - 1, 0), max(len(guide.s) - 2, 0))
    if len(guide.s) > 1:
        w = np.clip((np.asarray(s, float) - guide.s[i]) / (guide.s[i + 1] - guide.s[i]), 0.0, 1.0)[:, None]
        ref = guide.q[i] + w * (guide.q[i + 1] - guide.q[i])
    else:
        ref = np.broadcast_to(guide.q[0], q.shape)
    q = q + 2 * np.pi * np.round((ref - q) / (2 * np.pi))
    bad = ~robot.within_limits(q, 1e-9)
    if bad.any():
        k = int(np.argmax(bad))
        j = int(np.argmax((q[k] < robot.lower - 1e-9) | (q[k] > robot.upper + 1e-9)))
        raise PlanningError(
            course,
            "joint limit",
            k,
            float(s[k]),
            f"A{j + 1} would be {np.degrees(q[k, j]):.1f}° "
            f"(limits {np.degrees(robot.lower[j]):.0f}° … {np.degrees(robot.upper[j]):.0f}°)",
            kind=Failure.JOINT_LIMIT,
        )
    if len(q) > 1:
        step = np.abs(np.diff(q, axis=0)).max(axis=1)
        if step.max() > max_step:
            k = int(np.argmax(step)) + 1
            raise PlanningError(
                course,
                "no continuous joint path",
                k,
                float(s[k]),
                f"A{int(np.argmax(np.abs(np.diff(q, axis=0))[k - 1])) + 1} moves {np.degrees(step.max()):.1f}° between "
                f"samples {1e3 * (s[k] - s[k - 1]):.1f} mm apart (an abrupt change of tool "
                f"orientation, or a singularity)",
                kind=Failure.NO_JOINT_PATH,
            )
    return q
