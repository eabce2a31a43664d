"""Whole-laminate planning: plan every course, order each layer, plan the transfers between them.

    index ─prepare (stacking, placement)─▶ courses ─plan_course (both directions with
    allow_reverse)─▶ reach report + course variants ─transfer-time matrix─▶ nearest neighbour
    + 2-opt/relocate ─▶ order ─plan_clear_transfer─▶ timeline (deposit, transfers, total)

Cost of an order: the sum of the transfer durations from the end of one course to the start of
the next (plus home → first course and last course → home), as the daemon executes them: clear
transfers (:func:`layla_planner.transfer.plan_clear_transfer`, rest-to-rest ruckig motions with
the cell's transfer limits). The course durations do not depend on the order; the direction of a
course (``allow_reverse``) changes which end it starts from.

The matrix is an estimate made without sampling: each candidate of the clear transfer (direct,
lifted at one end, lifted at both) is timed in closed form (:func:`transfer_duration`) and the
direct/one-sided ones are checked against the mold box at a few points along their joint-space
line. The chosen order (and the file order it is compared with) are then planned exactly, tick by
tick, and every figure reported is from those exact transfers.

Layers are laid in file order (plies stack); each layer's order starts where the previous layer
ended. Courses that cannot be planned are listed (the reach report) and left out of both orders.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from .batch import CourseOutcome
from .cell import CellConfig
from .defects import overlap_warnings, screen_course
from .laminate import LaminateError, LaminateIndex
from .pathsearch import REACH_FAILURES, Failure, PlanningError
from .placement import Clearance, MoldBox, Placement, StackingDecision, prepare_course, resolve_stacking
from .planner import PlanOptions, plan_course
from .trajectory import DEPOSIT, Trajectory

if TYPE_CHECKING:
    from .transfer import ClearTransfer

__all__ = [
    "transfer_duration",
    "solve_order",
    "CoursePlan",
    "Problem",
    "Step",
    "Timeline",
    "LaminatePlan",
    "FailedTransfer",
    "plan_laminate",
]

#: Interior points of a joint-space line checked against the mold box in the cost estimate, and
#: the extra clearance (m) they must keep (a dip between them is then unlikely; the chosen
#: transfers are planned exactly and the order re-solved with any estimate that was short).
ESTIMATE_SAMPLES = 24
ESTIMATE_EXTRA = 0.0
#: Rounds of "solve, plan the chosen transfers exactly, correct the matrix".
REFINE_ROUNDS = 4
#: Cost (s) standing for "impossible" in the matrix (finite: keeps the arithmetic exact).
BIG = 1.0e6


# --------------------------------------------------------------------------------------------
# transfer durations
# --------------------------------------------------------------------------------------------
def transfer_duration(q0, q1, limits) -> np.ndarray:
    """Duration (s) of the time-optimal rest-to-rest straight joint motion q0 → q1, closed form.

    The motion :func:`layla_planner.transfer.plan_transfer` makes from rest: a 1-DOF jerk-limited
    profile on the line parameter λ ∈ [0, 1] with λ̇ ≤ V, λ̈ ≤ A, λ⃛ ≤ J the tightest of
    vmax/|Δq|, amax/|Δq|, jmax/|Δq| over the joints. Its duration (seven-phase S-curve, with the
    cruise or the constant-acceleration phases dropping out for short motions) equals ruckig's
    to round-off; the sampled block has ⌈T/dt⌉ ticks.

    Args:
        q0, q1: (..., 6) joints, rad (broadcast against each other).
        limits: ``(vmax, amax, jmax)`` (6,) each, rad/s, rad/s², rad/s³.

    Returns:
        Durations (...) in s (0 where q0 == q1).
    """
    d = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
    vmax, amax, jmax = (np.broadcast_to(np.asarray(x, float), (6,)) for x in limits)
    with np.errstate(divide="ignore", invalid="ignore"):
        V = np.min(np.where(d > 0, vmax / d, np.inf), axis=-1)
        A = np.min(np.where(d > 0, amax / d, np.inf), axis=-1)
        J = np.min(np.where(d > 0, jmax / d, np.inf), axis=-1)
        moving = np.isfinite(V)
        V, A, J = (np.where(moving, x, 1.0) for x in (V, A, J))
        a_full = V >= A * A / J  # the acceleration limit is reached on the way to V
        t_acc = np.where(a_full, V / A + A / J, 2.0 * np.sqrt(V / J))
        d_acc = 0.5 * V * t_acc
        cruise = 2.0 * d_acc <= 1.0
        T_cruise = 2.0 * t_acc + (1.0 - 2.0 * d_acc) / V
        # V not reached: the peak speed v with 2·d_acc(v) = 1
        v_a = 0.5 * A * (-A / J + np.sqrt((A / J) ** 2 + 4.0 / A))
        T_a = 2.0 * (v_a / A + A / J)
        T_j = 4.0 * (1.0 / (2.0 * J)) ** (1.0 / 3.0)
        T_short = np.where(v_a >= A * A / J, T_a, T_j)
        T = np.where(cruise, T_cruise, T_short)
    return np.where(moving, T, 0.0)


# --------------------------------------------------------------------------------------------
# the order (asymmetric open TSP through layer blocks, with optional course reversal)
# --------------------------------------------------------------------------------------------
def _tour_cost(Mx: np.ndarray, u: np.ndarray, S: int) -> float:
    path = np.concatenate(([S], u, [S]))
    return float(Mx[path[:-1], path[1:]].sum())


def _nearest_neighbour(Mx: np.ndarray, groups: np.ndarray, V: int, first: int | None, S: int) -> np.ndarray:
    """Greedy tour: the layers' blocks in order, within a block always the cheapest next course."""
    n = len(groups)
    tour: list[int] = []
    cur = S
    for g in np.unique(groups):
        todo = np.flatnonzero(groups == g)
        left = np.ones(len(todo), bool)
        for step in range(len(todo)):
            if not tour and first is not None:
                v = first
            else:
                cand = todo[:, None] * V + np.arange(V)[None, :]
                cost = Mx[cur, cand].copy()
                cost[~left] = np.inf
                v = int(cand.flat[int(np.argmin(cost))])
            tour.append(v)
            left[np.flatnonzero(todo == v // V)] = False
            cur = v
    assert len(tour) == n
    return np.asarray(tour, dtype=np.int64)


def _improve(Mx: np.ndarray, u: np.ndarray, groups: np.ndarray, V: int, S: int, max_iter: int) -> np.ndarray:
    """2-opt (segment reversal, courses flipped when V = 2) and relocation (one course moved,
    either direction), both within a layer's block, best move first, until none improves."""
    n = len(u)
    flip = (lambda x: x ^ 1) if V == 2 else (lambda x: x)
    ar = np.arange(n)
    gpos = groups[u // V]  # blocks are contiguous and stay so
    bs = np.searchsorted(gpos, gpos, side="left")
    be = np.searchsorted(gpos, gpos, side="right")
    same = gpos[:, None] == gpos[None, :]
    mask2 = same & ((ar[:, None] <= ar[None, :]) if V == 2 else (ar[:, None] < ar[None, :]))
    p = np.arange(n + 1)
    bad_move = (
        (p[None, :] < bs[:, None])
        | (p[None, :] > be[:, None])
        | (p[None, :] == ar[:, None])
        | (p[None, :] == ar[:, None] + 1)
    )
    for _ in range(max_iter):
        prev = np.concatenate(([S], u[:-1]))
        nxt = np.concatenate((u[1:], [S]))
        E = np.concatenate((Mx[prev, u], [Mx[u[-1], S]]))  # E[k]: edge into position k; E[n]: to the end
        P = np.concatenate(([0.0], np.cumsum(E)))
        fu = flip(u)
        best = -1e-9
        move: tuple | None = None
        # 2-opt: reverse positions i..j
        R = Mx[fu[1:], fu[:-1]]
        Q = np.concatenate(([0.0], np.cumsum(R)))
        A = Mx[prev[:, None], fu[None, :]]
        B = Mx[fu[:, None], nxt[None, :]]
        delta = A + (Q[None, :] - Q[:, None]) + B - (P[None, 2:] - P[:n, None])
        delta = np.where(mask2, delta, np.inf)
        k = int(np.argmin(delta))
        if delta.flat[k] < best:
            best, move = float(delta.flat[k]), ("2opt", k // n, k % n)
        # relocate the course at position i before position p (same block), variant x
        if n >= 3:
            gain = E[:n] + E[1:] - Mx[prev, nxt]
            X = np.stack((u, fu), axis=1) if V == 2 else u[:, None]
            prevs = np.concatenate(([S], u))
            at = np.concatenate((u, [S]))
            add = Mx[prevs[None, :, None], X[:, None, :]] + Mx[X[:, None, :], at[None, :, None]] - E[None, :, None]
            delta = add - gain[:, None, None]
            delta[bad_move] = np.inf
            k = int(np.argmin(delta))
            if delta.flat[k] < best:
                i, pp, var = np.unravel_index(k, delta.shape)
                best, move = float(delta.flat[k]), ("move", int(i), int(pp), int(X[i, var]))
        if move is None:
            break
        if move[0] == "2opt":
            _, i, j = move
            u = np.concatenate((u[:i], fu[i : j + 1][::-1], u[j + 1 :]))
        else:
            _, i, pp, x = move
            rest = np.delete(u, i)
            u = np.insert(rest, pp - 1 if pp > i else pp, x)
    return u


def solve_order(
    M: np.ndarray,
    s0: np.ndarray,
    e: np.ndarray,
    variants: int = 1,
    starts: int = 8,
    max_iter: int | None = None,
    initial=(),
    groups: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """A short open path through n courses: nearest neighbour from several starts + 2-opt/relocate.

    Args:
        M: (n·V, n·V) cost (s) from the end of node a to the start of node b; node = course·V +
            direction (V = 2 with reversal allowed: direction 1 is the other direction). Use
            :data:`BIG` for impossible nodes.
        s0: (n·V,) cost from the start configuration to each node's start.
        e: (n·V,) cost from each node's end to the final configuration (zeros: free end).
        variants: V, 1 or 2.
        starts: nearest-neighbour tours tried (the one from the start, then forced first courses
            of the cheapest s0), each improved; the best is kept.
        initial: further starting tours (node arrays, e.g. the file order), improved likewise, so
            the result is never worse than any of them.
        groups: (n,) non-decreasing block (layer) index of each course: the path visits the
            blocks in order and the moves keep every course in its block (default: one block).

    Returns:
        ``(nodes (n,), cost)``: the order as node indices and its cost under M, s, e.
    """
    V = int(variants)
    N = len(s0)
    n = N // V
    if n == 0:
        return np.zeros(0, np.int64), 0.0
    groups = np.zeros(n, np.int64) if groups is None else np.asarray(groups, np.int64)
    if len(groups) != n or np.any(np.diff(groups) < 0):
        raise ValueError("groups must give a non-decreasing block index for each of the n courses")
    S = N
    Mx = np.zeros((N + 1, N + 1))
    Mx[:N, :N] = M
    Mx[S, :N] = s0
    Mx[:N, S] = e
    max_iter = max_iter or 20 * n + 50
    firsts: list[int | None] = [None]
    first_block = np.flatnonzero(groups == groups[0])
    cand = (first_block[:, None] * V + np.arange(V)[None, :]).ravel()
    seen_courses: set[int] = set()
    for v in cand[np.argsort(s0[cand], kind="stable")]:
        if len(firsts) >= starts:
            break
        if int(v) // V not in seen_courses:
            seen_courses.add(int(v) // V)
            firsts.append(int(v))
    tours = [_nearest_neighbour(Mx, groups, V, f, S) for f in firsts] + [np.asarray(t, np.int64) for t in initial]
    best_u, best_c = None, np.inf
    for t in tours:
        u = _improve(Mx, t, groups, V, S, max_iter)
        c = _tour_cost(Mx, u, S)
        if c < best_c - 1e-12:
            best_u, best_c = u, c
    return best_u, best_c


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass
class CoursePlan:
    """One course planned in one direction."""

    layer: int
    course: int
    reversed: bool
    trajectory: Trajectory

    @property
    def q_start(self) -> np.ndarray:
        return self.trajectory.q_array()[0]

    @property
    def q_end(self) -> np.ndarray:
        return self.trajectory.q_array()[-1]

    @property
    def duration(self) -> float:
        """Time on the course (approach, deposit, retract), s: ticks × dt."""
        return self.trajectory.n * self.trajectory.dt

    @property
    def deposit_time(self) -> float:
        """Time laying tow (deposit phase, laser on), s."""
        return float(np.count_nonzero(self.trajectory.phase_array() == DEPOSIT)) * self.trajectory.dt

    @property
    def name(self) -> str:
        return f"L{self.layer} C{self.course}" + (" (rev)" if self.reversed else "")


@dataclass
class Problem:
    """A course that cannot be laid in the chosen placement (the reach report)."""

    layer: int
    course: int
    reversed: bool
    kind: Failure
    """What kind of failure (:class:`~layla_planner.pathsearch.Failure`)."""
    reason: str
    """The planner's headline (``unreachable``, ``joint limit``, ``waypoints too jagged…``)."""
    message: str
    """The whole message: where (sample, arc length, waypoint and file line) and why."""

    @property
    def reach(self) -> bool:
        """True for reach/joint-limit problems (the placement), False for the course's shape."""
        return self.kind in REACH_FAILURES


@dataclass(frozen=True)
class FailedTransfer:
    """A transfer that could not be made clear of the mold (``error`` says where); it counts 0 s
    in the figures and the plan lists it in :attr:`Timeline.errors`."""

    error: str
    waypoints: np.ndarray
    dt: float
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    roles: tuple = ()
    ticks: tuple = ()
    kind: str = "failed"
    vias: int = 0
    min_gap: float = float("nan")
    duration: float = 0.0

    @property
    def cost(self) -> float:
        return BIG


def _cost(t) -> float:
    return t.cost if isinstance(t, FailedTransfer) else t.duration


@dataclass
class Step:
    """A transfer and the course it leads to."""

    transfer: ClearTransfer | FailedTransfer
    course: CoursePlan


@dataclass
class Timeline:
    """Courses in laying order with the transfers before each, and the final transfer."""

    steps: list[Step] = field(default_factory=list)
    final: ClearTransfer | FailedTransfer | None = None
    """Transfer from the last course to the end configuration (home), or None."""

    @property
    def transfers(self) -> list:
        return [s.transfer for s in self.steps] + ([self.final] if self.final is not None else [])

    @property
    def errors(self) -> list[str]:
        """Transfers that could not be planned clear of the mold: ``"<from> → <to>: why"``."""
        out: list[str] = []
        prev = "start"
        for s in self.steps:
            if isinstance(s.transfer, FailedTransfer):
                out.append(f"{prev} → {s.course.name}: {s.transfer.error}")
            prev = s.course.name
        if isinstance(self.final, FailedTransfer):
            out.append(f"{prev} → end: {self.final.error}")
        return out

    @property
    def deposit_time(self) -> float:
        return sum(s.course.deposit_time for s in self.steps)

    @property
    def course_time(self) -> float:
        return sum(s.course.duration for s in self.steps)

    @property
    def transfer_time(self) -> float:
        return sum(t.duration for t in self.transfers)

    @property
    def total(self) -> float:
        return self.course_time + self.transfer_time

    @property
    def share(self) -> float:
        """Fraction of the total time laying tow."""
        return self.deposit_time / self.total if self.total > 0 else 0.0

    def layer_figures(self) -> list[dict]:
        """Per layer (in order): courses, deposit/course/transfer/total time (s), share; the
        transfer into a layer's first course counts for that layer, the final one for the last."""
        out: dict[int, dict] = {}
        for s in self.steps:
            f = out.setdefault(
                s.course.layer,
                {"layer": s.course.layer, "courses": 0, "deposit_time": 0.0, "course_time": 0.0, "transfer_time": 0.0},
            )
            f["courses"] += 1
            f["deposit_time"] += s.course.deposit_time
            f["course_time"] += s.course.duration
            f["transfer_time"] += s.transfer.duration
        if self.final is not None and self.steps:
            out[self.steps[-1].course.layer]["transfer_time"] += self.final.duration
        for f in out.values():
            f["total"] = f["course_time"] + f["transfer_time"]
            f["share"] = f["deposit_time"] / f["total"] if f["total"] > 0 else 0.0
        return list(out.values())


@dataclass
class LaminatePlan:
    """The result of :func:`plan_laminate`."""

    source: str
    stacking: StackingDecision
    placement: Placement
    box: MoldBox
    clearance: Clearance
    problems: list[Problem]
    sequence: Timeline
    """The laying order chosen (``order="sequence"``) or the file order (``order="file"``)."""
    file_order: Timeline | None
    """The file order, all courses in the file's direction (for the comparison), or None."""
    allow_reverse: bool
    order: str
    times: dict[str, float]
    """Wall-clock planning times, s: courses, matrix, ordering, transfers, total."""
    planned: dict[tuple[int, int], list[CoursePlan]]
    """Every planned variant by (layer, course)."""
    unplanned: list[tuple[int, int]]
    """(layer, course) of the selected courses planned in no direction, in file order."""

    @property
    def saving(self) -> float:
        """Cycle time saved against the file order, s (0 without the comparison)."""
        return self.file_order.total - self.sequence.total if self.file_order is not None else 0.0

    def laying_order(self, include_unplanned: bool = True) -> list[tuple[int, int, bool]]:
        """``(layer, course, reversed)`` in laying order; courses that could not be planned follow
        the others of their layer (in file order) when ``include_unplanned``."""
        out: list[tuple[int, int, bool]] = []
        for lay in self.layers:
            out += [
                (s.course.layer, s.course.course, s.course.reversed)
                for s in self.sequence.steps
                if s.course.layer == lay
            ]
            if include_unplanned:
                out += [(la, c, self.placement_reverse) for la, c in self.unplanned if la == lay]
        return out

    placement_reverse: bool = False
    """The direction given to courses that could not be planned (the requested one)."""
    layers: list[int] = field(default_factory=list)
    """The layers laid, in order."""

    def to_json(self) -> dict:
        """A plain dict (SI units) of the plan: placement, reach report, sequence with each transfer."""

        def transfer(t) -> dict:
            if isinstance(t, FailedTransfer):
                return {"kind": "failed", "error": t.error, "waypoints": np.asarray(t.waypoints).tolist()}
            return {
                "duration": t.duration,
                "ticks": int(len(t.q)),
                "kind": t.kind,
                "vias": t.vias,
                "min_clearance": None if not np.isfinite(t.min_gap) else t.min_gap,
                # the closest pair of collision bodies over every tick (safety.min_clearance)
                "min_distance": None if not np.isfinite(t.clearance) else t.clearance,
                "closest_pair": list(t.closest),
                "closest_tick": t.closest_tick,
                "segments": [{"role": r, "ticks": k, "duration": k * t.dt} for r, k in zip(t.roles, t.ticks)],
                "waypoints": np.asarray(t.waypoints).tolist(),
            }

        def timeline(tl: Timeline | None) -> dict | None:
            if tl is None:
                return None
            return {
                "errors": tl.errors,
                "totals": {
                    "courses": len(tl.steps),
                    "deposit_time": tl.deposit_time,
                    "course_time": tl.course_time,
                    "transfer_time": tl.transfer_time,
                    "total": tl.total,
                    "deposit_share": tl.share,
                },
                "layers": tl.layer_figures(),
                "steps": [
                    {
                        "layer": s.course.layer,
                        "course": s.course.course,
                        "reversed": s.course.reversed,
                        "transfer": transfer(s.transfer),
                        "duration": s.course.duration,
                        "deposit_time": s.course.deposit_time,
                        "ticks": s.course.trajectory.n,
                        "length": s.course.trajectory.info.length,
                        "laydown_speed": s.course.trajectory.info.laydown_speed,
                        "q_start": s.course.q_start.tolist(),
                        "q_end": s.course.q_end.tolist(),
                    }
                    for s in tl.steps
                ],
                "final_transfer": transfer(tl.final) if tl.final is not None else None,
            }

        seq = timeline(self.sequence)
        base = timeline(self.file_order)
        if base is not None:
            base.pop("steps")  # the order is the file's; the figures are what matter
        return {
            "laminate": self.source,
            "order": self.order,
            "allow_reverse": self.allow_reverse,
            "stacking": {"mode": self.stacking.mode, "reason": self.stacking.reason},
            "placement": {"offset": list(self.placement.offset), "yaw_deg": self.placement.yaw_deg},
            "mold_box": {"lo": self.box.lo.tolist(), "hi": self.box.hi.tolist(), "table_z": self.box.table_z},
            "clearance": {
                "margin": self.clearance.margin,
                "table_margin": self.clearance.table_margin,
                "height": self.clearance.height,
            },
            "reach": [
                {
                    "layer": p.layer,
                    "course": p.course,
                    "reversed": p.reversed,
                    "reach_problem": p.reach,
                    "kind": p.kind,
                    "reason": p.reason,
                    "message": p.message,
                }
                for p in self.problems
            ],
            "unplanned": [{"layer": la, "course": c} for la, c in self.unplanned],
            "sequence": seq,
            "file_order": base,
            "saving": self.saving if self.file_order is not None else None,
            "planning_time": self.times,
            "units": "SI: lengths m, times s, joints rad (A1..A6, KUKA axis values)",
        }


# --------------------------------------------------------------------------------------------
# the cost estimate
# --------------------------------------------------------------------------------------------
class _Ends:
    """Course ends (or the start/home configuration) as the estimate sees them."""

    def __init__(self, q: np.ndarray, planner) -> None:
        self.q = np.asarray(q, float).reshape(-1, 6)
        P = len(self.q)
        g = planner.gaps(self.q).min(axis=1)
        self.clear = g >= 0.0
        self.up = np.full((P, 6), np.nan)
        for i in range(P):
            u = planner.up(self.q[i])
            if u is not None:
                self.up[i] = u
        self.has_up = np.isfinite(self.up).all(axis=1)
        self.t_vert = np.where(self.has_up, transfer_duration(self.q, np.nan_to_num(self.up), planner.limits), BIG)

    def take(self, idx) -> "_Ends":
        out = object.__new__(_Ends)
        for name in ("q", "clear", "up", "has_up", "t_vert"):
            setattr(out, name, getattr(self, name)[idx])
        return out


def _lines_clear(planner, qa: np.ndarray, qb: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """For pairs (P, 6), whether the joint-space lines qa → qb keep clear at ESTIMATE_SAMPLES
    points (every third first: most lines that fail are rejected there)."""
    lam = np.linspace(0.0, 1.0, ESTIMATE_SAMPLES + 2)[1:-1]
    out = np.zeros(len(qa), bool)
    keep = np.ones(len(qa), bool)  # after the coarse pass: the lines still worth the fine pass
    for lams in (lam[1::3], lam):
        idx = np.flatnonzero(~out) if lams is lam else np.arange(len(qa))
        if lams is lam:
            idx = idx[keep[idx]]
        ok = np.ones(len(idx), bool)
        for s in range(0, len(idx), chunk):
            i = idx[s : s + chunk]
            a, b = qa[i], qb[i]
            q = a[:, None, :] + lams[None, :, None] * (b - a)[:, None, :]
            g = planner.gaps(q.reshape(-1, 6)).min(axis=1).reshape(len(i), len(lams))
            ok[s : s + chunk] = (g >= ESTIMATE_EXTRA).all(axis=1)
        if lams is not lam:
            keep = np.zeros(len(qa), bool)
            keep[idx[ok]] = True
        else:
            out[idx[ok]] = True
    return out


def _estimate(planner, fr: _Ends, to: _Ends) -> np.ndarray:
    """(P_from, P_to) estimated clear-transfer durations from the ``fr`` ends to the ``to`` ends."""
    lim = planner.limits
    qa, qb = fr.q[:, None, :], to.q[None, :, :]
    ua, ub = np.nan_to_num(fr.up)[:, None, :], np.nan_to_num(to.up)[None, :, :]
    half = 0.5 * planner.dt  # a block ends on a tick: on average half a tick more per segment
    best = np.where(
        fr.has_up[:, None] & to.has_up[None, :],
        fr.t_vert[:, None] + transfer_duration(ua, ub, lim) + to.t_vert[None, :] + 3 * half,
        BIG,
    )
    cands = [
        (fr.clear[:, None] & to.clear[None, :], lambda: transfer_duration(qa, qb, lim) + half, "qq"),
        (
            fr.clear[:, None] & to.has_up[None, :],
            lambda: transfer_duration(qa, ub, lim) + to.t_vert[None, :] + 2 * half,
            "qu",
        ),
        (
            fr.has_up[:, None] & to.clear[None, :],
            lambda: fr.t_vert[:, None] + transfer_duration(ua, qb, lim) + 2 * half,
            "uq",
        ),
    ]
    Pa, Pb = best.shape
    for ok, dur, kind in cands:
        if not ok.any():
            continue
        t = np.broadcast_to(dur(), best.shape)
        ia, ib = np.nonzero(ok & (t < best))
        if not len(ia):
            continue
        A = fr.q[ia] if kind[0] == "q" else fr.up[ia]
        B = to.q[ib] if kind[1] == "q" else to.up[ib]
        good = _lines_clear(planner, A, B)
        best[ia[good], ib[good]] = t[ia[good], ib[good]]
    return best


# --------------------------------------------------------------------------------------------
# the whole laminate
# --------------------------------------------------------------------------------------------
def plan_laminate(
    index: LaminateIndex,
    cell: CellConfig,
    *,
    layers: list[int] | None = None,
    courses: list[int] | None = None,
    placement: Placement = Placement(),
    options: PlanOptions = PlanOptions(),
    allow_reverse: bool = False,
    clearance: Clearance = Clearance(),
    robot=None,
    start: np.ndarray | None = None,
    end: np.ndarray | str | None = "home",
    order: str = "sequence",
    compare: bool = True,
    box: MoldBox | None = None,
    stacking: StackingDecision | None = None,
    progress: Callable[[CourseOutcome], None] | None = None,
    mold=None,
    layer_evidence: dict | None = None,
) -> LaminatePlan:
    """Plan a laminate: every selected course, its reach, the laying order and the transfers.

    Args:
        index: the laminate file's index.
        cell: the cell (robot, placement, ply thickness, transfer limits).
        layers: layers to lay, in this order (default: every layer in file order).
        courses: course numbers, looked up in each of those layers (default: all); laid in the
            order found best, compared with the file order.
        placement: stacking mode and placement override.
        options: planning options of every course; ``options.reverse`` lays every course reversed
            (the "file direction" is then the reversed one).
        allow_reverse: each course may be laid in either direction (both are planned).
        clearance: margins and clearance height of the transfers.
        robot: robot model (default: the cell's).
        start: joints (6,) the robot starts from (default: home).
        end: joints (6,) to return to after the last course, ``"home"`` (default) or None (stay).
        order: ``"sequence"`` (optimise) or ``"file"`` (file order, file direction).
        compare: also plan the file order, for the saving.
        box: the mold box (default: the whole file's, stacked and placed).
        stacking: the stacking decision if already made (default: ``resolve_stacking`` of
            ``placement.stacking``).
        mold: the mold surface (:func:`layla_planner.surface.laminate_mold`; default: reconstructed
            from the file's waypoints, stacked and placed as ``placement`` says).
        layer_evidence: ``(layer, course) → LayerEvidence``, what the courses of each layer show
            about each other (:func:`layla_planner.layer_checks.layer_evidence`; default: worked
            out here from the selected layers' courses).
        progress: called after each course is planned with its
            :class:`~layla_planner.batch.CourseOutcome` (layer, course, wall time and, when it
            failed in every direction, the last failure; no trajectory figures).

    Returns:
        A :class:`LaminatePlan`. Courses that cannot be planned are in ``problems`` and
        ``unplanned`` and take no part in the orders.

    Raises:
        layla_planner.transfer.TransferError: a transfer between two planned courses cannot be made
            clear of the mold (rare: a lifted pose out of reach).
    """
    from layla_planner.collision import cell_collision_model, check_samples
    from layla_planner.surface import mold_body
    from layla_planner.transfer import TransferError, ClearPlanner, plan_clear_transfer, transfer_limits

    if order not in ("sequence", "file"):
        raise ValueError(f"order must be 'sequence' or 'file', got {order!r}")
    t_all = time.perf_counter()
    robot = robot or cell.robot_model()
    limits = transfer_limits(robot, cell.transfer)
    dt = options.sample_step(cell)
    tcp = cell.tcp_matrix()
    stacking = stacking or resolve_stacking(index, cell, placement.stacking)
    if mold is None:
        from .surface import laminate_mold

        mold = laminate_mold(
            index, cell, stacking.mode, placement.offset, placement.yaw_deg, mesh=cell.mold.mesh, repair=options.repair
        )
    box = box or MoldBox.from_index(index, cell, placement, stacking)
    collision = cell_collision_model(cell, box, robot, surface=mold_body(mold))
    ranks = {layer: k + 1 for k, layer in enumerate(index.layers())}
    q_home = cell.home()
    q_start = q_home if start is None else np.asarray(start, float)
    q_end = q_home if (isinstance(end, str) and end == "home") else (None if end is None else np.asarray(end, float))

    # 1. plan every course (both directions if allowed)
    layer_list = list(layers) if layers else index.layers()
    if courses is None:
        entries = [e for layer in layer_list for e in index.select(layer)]
    else:  # the numbers looked up in every selected layer (each must exist in one of them)
        wanted = set(courses)
        entries = [e for layer in layer_list for e in index.select(layer) if e.course in wanted]
        missing = wanted - {e.course for e in entries}
        if missing:
            index.select(layer_list[0] if len(layer_list) == 1 else None, sorted(missing))  # raises
            raise LaminateError(index.source, None, f"course(s) {sorted(missing)} not in layers {layer_list}")
    if layer_evidence is None:
        from .layer_checks import layer_evidence as find_layer_evidence

        chosen = {e.layer for e in entries}
        layer_evidence = find_layer_evidence([index.read(e) for e in index.entries if e.layer in chosen])
    dirs = (False, True) if allow_reverse else (bool(options.reverse),)
    planned: dict[tuple[int, int], list[CoursePlan]] = {}
    problems: list[Problem] = []
    unplanned: list[tuple[int, int]] = []
    t0 = time.perf_counter()
    for e in entries:
        t_course = time.perf_counter()
        course = index.read(e)
        got: list[CoursePlan] = []
        layer = layer_evidence.get((e.layer, e.course))
        warnings = overlap_warnings(course, layer)
        # defects are found in the file's own axes, before the laminate turns, with what the
        # course's layer shows about it
        if placement.yaw_deg or layer is not None:
            try:
                course, _ = screen_course(course, cell.process.min_course_length, options.repair, layer=layer)
            except PlanningError as err:
                problems.extend(Problem(e.layer, e.course, rev, err.kind, err.reason, err.what) for rev in dirs)
                course = None
        if course is not None:
            course = prepare_course(course, ranks[e.layer], cell, stacking.mode, placement.offset, placement.yaw_deg)
        for rev in dirs if course is not None else ():
            try:
                res = plan_course(
                    course,
                    cell,
                    robot,
                    PlanOptions(
                        speed=options.speed,
                        exact=options.exact,
                        dt=dt,
                        reverse=rev,
                        max_deviation=options.max_deviation,
                        repair=options.repair,
                    ),
                    mold=mold,
                    collision=collision,
                )
            except PlanningError as err:
                problems.append(Problem(e.layer, e.course, rev, err.kind, err.reason, err.what))
                continue
            res.trajectory.info.warnings = warnings + res.trajectory.info.warnings
            got.append(CoursePlan(e.layer, e.course, rev, res.trajectory))
        if got:
            planned[(e.layer, e.course)] = got
        else:
            unplanned.append((e.layer, e.course))
        if progress is not None:
            done = CourseOutcome(e.layer, e.course, e.n_points, wall_time=time.perf_counter() - t_course)
            if not got:
                done.fail(problems[-1].kind, problems[-1].reason, problems[-1].message)
            progress(done)
    # one problem per course when it fails in both directions with the same reason
    problems = _merge_problems(problems, allow_reverse, planned)
    times = {"courses": time.perf_counter() - t0}

    cp = ClearPlanner(robot, tcp, box, clearance, limits, dt)
    cache: dict[tuple[bytes, bytes], object] = {}

    def exact(qa: np.ndarray, qb: np.ndarray):
        key = (np.asarray(qa, float).tobytes(), np.asarray(qb, float).tobytes())
        t = cache.get(key)
        if t is None:
            try:
                t = plan_clear_transfer(
                    qa,
                    qb,
                    limits,
                    dt,
                    robot=robot,
                    tcp=tcp,
                    box=box,
                    clearance=clearance,
                    collision=collision,
                    min_clearance=cell.safety.min_clearance,
                )
                hit = check_samples(collision, t.q, closest=False)
                if not hit.ok:
                    raise TransferError(f"transfer collides: {hit.describe(np.arange(len(t.q)) * dt)}")
            except TransferError as err:
                t = FailedTransfer(str(err), np.stack((qa, qb)), dt)
            cache[key] = t
        return t

    # 2. order each layer
    t0 = time.perf_counter()
    t_matrix = 0.0
    rounds = 0
    order_nodes: list[CoursePlan] = []
    V = 2 if allow_reverse else 1
    layer_seq = [la for la in layer_list if any(k[0] == la for k in planned)]
    keys_of = {
        la: [(e.layer, e.course) for e in entries if e.layer == la and (e.layer, e.course) in planned]
        for la in layer_seq
    }
    if not layer_seq:
        pass  # nothing could be planned
    elif order == "file":
        order_nodes = [_file_variant(planned[k], bool(options.reverse)) for la in layer_seq for k in keys_of[la]]
    else:
        tm = time.perf_counter()
        nodes: list[CoursePlan | None] = []
        groups: list[int] = []
        blocks: list[slice] = []
        file_tour: list[int] = []
        for g, layer in enumerate(layer_seq):
            lo = len(nodes)
            for k in keys_of[layer]:
                by_dir = {p.reversed: p for p in planned[k]}
                fv = _file_variant(planned[k], bool(options.reverse))
                file_tour.append(len(nodes) + (int(fv.reversed) if V == 2 else 0))
                nodes += [by_dir.get(False), by_dir.get(True)] if V == 2 else [planned[k][0]]
                groups.append(g)
            blocks.append(slice(lo, len(nodes)))
        N = len(nodes)
        ok = np.array([n is not None for n in nodes])
        starts = _Ends(np.array([n.q_start if n is not None else q_home for n in nodes]), cp)
        ends = _Ends(np.array([n.q_end if n is not None else q_home for n in nodes]), cp)
        M = np.full((N, N), BIG)
        for g, blk in enumerate(blocks):  # within a layer, and into the next one
            M[blk, blk] = _estimate(cp, ends.take(blk), starts.take(blk))
            if g + 1 < len(blocks):
                nb = blocks[g + 1]
                M[blk, nb] = _estimate(cp, ends.take(blk), starts.take(nb))
        s0 = np.full(N, BIG)
        s0[blocks[0]] = _estimate(cp, _Ends(q_start, cp), starts.take(blocks[0]))[0]
        e_cost = np.zeros(N)
        if q_end is not None:
            e_cost[blocks[-1]] = _estimate(cp, ends.take(blocks[-1]), _Ends(q_end, cp))[:, 0]
        M[~ok, :] = BIG
        M[:, ~ok] = BIG
        s0[~ok] = BIG
        e_cost[~ok] = BIG
        t_matrix = time.perf_counter() - tm
        groups_a = np.asarray(groups, np.int64)
        file_tour_a = np.asarray(file_tour, np.int64)
        tours = [file_tour_a]
        if V == 2:  # first the best order keeping the file's directions: a start 2-opt may miss
            sub, _, r = _refine(
                [nodes[int(i)] for i in file_tour_a],
                M[np.ix_(file_tour_a, file_tour_a)].copy(),
                s0[file_tour_a].copy(),
                e_cost[file_tour_a].copy(),
                1,
                groups_a,
                [np.arange(len(file_tour_a))],
                q_start,
                q_end,
                exact,
            )
            rounds += r
            tours.append(file_tour_a[sub])
        u, _, r = _refine(nodes, M, s0, e_cost, V, groups_a, tours, q_start, q_end, exact)
        rounds += r
        order_nodes = [nodes[int(x)] for x in u]
    times["matrix"] = t_matrix
    times["ordering"] = time.perf_counter() - t0 - t_matrix
    times["rounds"] = rounds
    times["exact_transfers"] = len(cache)

    # 3. exact transfers (mostly planned already while ordering)
    t0 = time.perf_counter()

    def timeline(seq: list[CoursePlan]) -> Timeline:
        tl = Timeline()
        q = q_start
        for c in seq:
            tl.steps.append(Step(exact(q, c.q_start), c))
            q = c.q_end
        if q_end is not None and seq:
            tl.final = exact(q, q_end)
        return tl

    sequence = timeline(order_nodes)
    base = None
    if compare and order == "sequence":
        base = timeline([_file_variant(planned[k], bool(options.reverse)) for la in layer_seq for k in keys_of[la]])
    elif compare:
        base = sequence
    times["transfers"] = time.perf_counter() - t0
    times["total"] = time.perf_counter() - t_all
    return LaminatePlan(
        source=index.source,
        stacking=stacking,
        placement=placement,
        box=box,
        clearance=clearance,
        problems=problems,
        sequence=sequence,
        file_order=base,
        allow_reverse=allow_reverse,
        order=order,
        times=times,
        planned=planned,
        unplanned=unplanned,
        placement_reverse=bool(options.reverse),
        layers=layer_list,
    )


def _refine(nodes, M, s0, e_cost, V, groups, tours, q_start, q_end, exact) -> tuple[np.ndarray, float, int]:
    """Solve on the estimated matrix, plan the chosen order's transfers exactly (written into M,
    s0, e_cost), re-solve until the order repeats; the best exactly planned of all orders seen
    (the starting ``tours`` included) wins. Returns (nodes, exact cost, rounds)."""

    def exact_cost(tour: np.ndarray) -> float:
        total, q_prev, prev = 0.0, q_start, None
        for x in tour:
            x = int(x)
            t = _cost(exact(q_prev, nodes[x].q_start))
            if prev is None:
                s0[x] = t
            else:
                M[prev, x] = t
            total += t
            q_prev, prev = nodes[x].q_end, x
        if q_end is not None:
            e_cost[prev] = t = _cost(exact(q_prev, q_end))
            total += t
        return total

    evaluated = [(exact_cost(t), i, t) for i, t in enumerate(tours)]
    tours = list(tours)
    u_prev = None
    rnd = 0
    for rnd in range(REFINE_ROUNDS):
        u, _ = solve_order(M, s0, e_cost, V, initial=tours, groups=groups)
        if u_prev is not None and np.array_equal(u, u_prev):
            break  # its transfers are exact already: the order is consistent
        evaluated.append((exact_cost(u), len(evaluated), u))
        tours.append(u)
        u_prev = u
    cost, _, u = min(evaluated, key=lambda c: (c[0], c[1]))
    return u, cost, rnd + 1


def _file_variant(variants: list[CoursePlan], reverse: bool) -> CoursePlan:
    """The variant in the file's (requested) direction, else the one there is."""
    for v in variants:
        if v.reversed == reverse:
            return v
    return variants[0]


def _merge_problems(problems: list[Problem], allow_reverse: bool, planned) -> list[Problem]:
    """Problems of courses laid in neither direction, one per course and reason; with reversal
    allowed a direction that fails while the other plans is kept (flagged by ``reversed``)."""
    out: list[Problem] = []
    seen: set[tuple[int, int, str]] = set()
    for p in problems:
        key = (p.layer, p.course, p.reason)
        if (p.layer, p.course) not in planned:
            if key in seen:
                continue
            seen.add(key)
        out.append(p)
    return out
