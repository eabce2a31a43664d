"""The planning pipeline of one course: waypoints → 4 ms joint trajectory at constant laydown speed.

    Course ─fit─▶ CourseFit ─extend─▶ ToolPath ─frames─▶ tool0 poses ─search─▶ JointPath
           ─fine IK─▶ q(s), q′, q″, q‴ ─speed limit + ramps─▶ TimeLaw ─exact IK @ 4 ms─▶ Trajectory

Every stage is a function of the previous one's output (see the modules named above); this
module only strings them together, checks the result at the 4 ms ticks and reports.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import timing
from .cell import CellConfig
from .collision import CollisionModel
from .defects import RADIUS_CHORD, screen_course, waypoint_radius
from .fitting import CenterlineFitter, CourseFit
from .geometry import ToolPath, build_tool_path, curvature, tcp_frames
from .laminate import Course
from .options import PlanOptions
from .pathsearch import Failure, JointPath, PlanningError, follow, search
from .robot import AXES, RobotModel
from .surface import Mold
from .trajectory import APPROACH, DEPOSIT, RETRACT, Trajectory, TrajectoryInfo
from .transforms import inverse, stack_product

#: Arc-length spacing of the graph-search samples and of the fine joint grid (m).
SEARCH_SPACING = 0.025
FINE_SPACING = 0.001
#: Extra safety factor applied when a 4 ms check finds a limit exceeded and the speed is cut.
RETRY_FACTOR = 0.98
MAX_ATTEMPTS = 5
#: The lift is built this much higher than ``process.lift_height`` (which is then checked).
LIFT_MARGIN = 1.05
#: Samples per window of the collision check's coarse pass (every sample is still checked): at
#: laydown speed 8 (32 ms) bounds the bodies' motion tightly enough that few windows need a
#: sample-by-sample look; 16 left twice the work (measured on complexPath courses).
COLLISION_STRIDE = 8
#: Fine samples each side of where the current fit is speed-limited on which a refit's speed
#: limit is bounded first (:func:`_may_beat`): 30 mm.
BOUND_WINDOW = 30


@dataclass
class PlanResult:
    """A planned course with the intermediate products (for reports, plots and tests)."""

    trajectory: Trajectory
    fit: CourseFit
    path: ToolPath
    joint_path: JointPath
    time_law: timing.TimeLaw
    tick_s: np.ndarray
    tick_sdot: np.ndarray
    stage_times: dict[str, float] = field(default_factory=dict)
    """CPU time (s, this thread's) of each stage: defects, fit, path, search, joint path, time
    law, ticks, collision, roller (refits included in their stages)."""
    course: Course | None = None
    """The course as planned: after the repairs of ``trajectory.info.repairs`` (else as given)."""


def flange_poses(path: ToolPath, s: np.ndarray, base_T_laminate: np.ndarray, tcp_inv: np.ndarray) -> np.ndarray:
    """tool0 poses (K, 4, 4) in the robot base frame for arc lengths s along the tool path."""
    return stack_product(base_T_laminate, tcp_frames(path, s), tcp_inv)


#: Units a file might be in instead of metres, for the out-of-reach message: (name, metres per unit).
_OTHER_UNITS = (("centimetres", 0.01), ("inches", 0.0254), ("millimetres", 0.001))


def _check_within_reach(course: Course, cell: CellConfig, robot: RobotModel, name: str) -> None:
    """Refuse at once a course with a waypoint farther from the robot's base than any TCP can be
    (:func:`~.kinematics.reach_bound`; the fit and the search would only find it out later, on a
    course in centimetres after seconds), naming the waypoint, its line and, when the file's
    coordinates read in another unit would be in reach, that unit.

    Raises:
        PlanningError: ``Failure.UNREACHABLE``.
    """
    from .kinematics import reach_bound

    bound = reach_bound(robot, cell.tcp_matrix())
    T = cell.laminate_matrix()

    def dist(scale: float) -> np.ndarray:
        return np.linalg.norm(scale * course.points @ T[:3, :3].T + T[:3, 3], axis=1)

    r = dist(1.0)
    far = np.flatnonzero(r > bound)
    if not far.size:
        return
    i = int(far[np.argmax(r[far])])
    units = [unit for unit, k in _OTHER_UNITS if dist(k).max() <= bound]
    hint = (
        f"; read in {', '.join(units[:-1]) + ' or ' if len(units) > 1 else ''}{units[-1]}, the course would be "
        "in reach: is the file in metres?"
        if units
        else "; check the cell's laminate placement ([placement]) and the file's units (metres)"
    )
    raise PlanningError(
        name,
        "out of reach",
        detail=(
            f"waypoint {i} (line {int(course.lines[i])} of {course.source}) is {r[i]:.2f} m from the robot base, "
            f"farther than any TCP of {robot.name} with this tool can be ({bound:.2f} m); "
            f"{far.size} of the course's {len(r)} waypoints are beyond it{hint}"
        ),
        kind=Failure.UNREACHABLE,
    )


def plan_course(
    course: Course,
    cell: CellConfig,
    robot: RobotModel | None = None,
    options: PlanOptions = PlanOptions(),
    mold: Mold | None = None,
    collision: CollisionModel | None = None,
) -> PlanResult:
    """Plan one course of a laminate for a cell.

    ``mold``: the surface the laminate is laid on (:func:`layla_planner.surface.laminate_mold`):
    a three-column course is laid on it (heights from the surface, roller along its normal).
    Six-column courses keep their own normals; without a mold a three-column course is laid as
    it is, the roller along the laminate +z made orthogonal to the travel direction.

    ``collision``: the cell's collision model (:func:`layla_planner.collision.cell_collision_model`
    with the laminate's mold box); every 4 ms sample of the course is checked against it (the
    head not against the mold where the roller is on it). None: the model of the cell with the
    box around this course's waypoints as the mold.

    Raises:
        PlanningError: unreachable pose, joint limit, singularity or infeasible time law — the
            message names the course, the sample/waypoint and why.
    """
    t_begin = time.perf_counter()
    times: dict[str, float] = {}  # CPU time of this thread per stage, s (a loaded machine's wait not in it)

    def lap(name: str, t0: float) -> float:
        t1 = time.thread_time()
        times[name] = times.get(name, 0.0) + (t1 - t0)
        return t1

    robot = robot or cell.robot_model()
    dt = options.sample_step(cell)
    proc = cell.process
    name = f"layer {course.layer} course {course.course}"
    v_req = float(options.speed if options.speed is not None else proc.laydown_speed)
    if not (0.0 < v_req < 2.0):
        raise PlanningError(name, f"laydown speed {v_req} m/s is not in (0, 2)", kind=Failure.SPEED)
    # export defects (columns sorted on their own, …): refused, or repaired with options.repair
    t0 = time.thread_time()
    course, repaired = screen_course(course, proc.min_course_length, options.repair)
    _check_within_reach(course, cell, robot, name)
    lap("defects", t0)
    points, normals = course.points, course.normals
    if options.reverse:
        points = points[::-1]
        normals = normals[::-1] if normals is not None else None
    # the mold: the roller is pressed along its normal and the course lies on it
    surface, offset, height_corr = None, 0.0, 0.0
    cover = None  # where the mold is known: beyond it the lifts rise by an allowance
    normals_note = ""
    if normals is not None and mold is not None and mold.source == "flat":
        # every waypoint of the file at one height: the mold is that plane, its normal certain;
        # normals tilted off it are the export's (laid on the mold, as on a mesh, and said)
        normals_note = _normals_against(
            normals, np.tile([0.0, 0.0, 1.0], (len(normals), 1)), course, False, "flat mold"
        )
        if normals_note:
            normals = None
    if normals is not None and not (mold is not None and mold.source == "mesh"):
        source = "file"
        if mold is not None and mold.source == "reconstructed":
            cover = mold.surface_of(course.layer)  # the file's normals, its waypoints' area
    elif mold is not None and mold.source != "flat":
        surface, offset, source = mold.surface_of(course.layer), mold.offset(course.layer), mold.source
        cover = surface
    else:
        source = "flat"
    fit_normals = normals
    if surface is not None:
        foot, fit_normals = surface.lift(points, offset)
        if normals is not None:  # a six-column course on a mesh: laid on it, its normals compared
            normals_note = _normals_against(normals, fit_normals, course, options.reverse, "mold mesh")
        gap = np.linalg.norm(points - foot, axis=1)
        height_corr = float(gap.max())
        if height_corr > proc.max_height_correction:
            i = int(np.argmax(gap))
            i = len(course.points) - 1 - i if options.reverse else i
            raise PlanningError(
                name,
                "waypoints off the mold surface",
                detail=(
                    f"waypoint {i} (line {int(course.lines[i])} of {course.source}) is "
                    f"{height_corr * 1e3:.1f} mm off the {source} mold surface ({mold.detail}), more "
                    f"than the {proc.max_height_correction * 1e3:.0f} mm of a height terrace "
                    f"(process.max_height_correction): give the mold as a mesh (--mold)"
                ),
                kind=Failure.OFF_MOLD,
            )
        points = foot
    t0 = time.thread_time()
    max_dev = options.max_deviation if options.max_deviation is not None else proc.max_fit_deviation

    fitter: list[CenterlineFitter] = []  # one setup for every tolerance tried

    def fit_with(tolerance: float) -> CourseFit:
        try:
            if not fitter:
                fitter.append(
                    CenterlineFitter(points, options.exact, min_radius=proc.min_steering_radius, normals=fit_normals)
                )
            return fitter[0].fit(tolerance)
        except ValueError as e:
            raise PlanningError(name, f"cannot fit the course: {e}", kind=Failure.FIT) from None

    fit = fit_with(proc.fit_tolerance)
    _check_fit(fit, course, options, proc, max_dev, name)
    t0 = lap("fit", t0)
    frames = (cell.laminate_matrix(), inverse(cell.tcp_matrix()))  # base ← laminate, TCP → tool0
    geo = _geometry(fit, normals, surface, offset, cell, robot, course, options, name, lap, frames, cover=cover)
    assert geo is not None  # None only for a refit that cannot win (beat)
    t0 = time.thread_time()
    # not reachable at the requested speed: spend the unused deviation budget on a smoother fit
    # where that allows a higher speed (the smoothest fits within 60 % and 90 % of the budget)
    if geo.limit.speed < v_req and not options.exact and fit.method == "p-spline":
        for share in (0.6, 0.9):
            tol = share * max_dev
            if tol <= max(fit.tolerance, fit.max_dev):
                continue
            try:
                alt_fit = fit_with(tol)
                if alt_fit.max_dev > max_dev or alt_fit.max_curvature * proc.min_steering_radius > 1.05:
                    continue
                alt = _geometry(
                    alt_fit,
                    normals,
                    surface,
                    offset,
                    cell,
                    robot,
                    course,
                    options,
                    name,
                    lap,
                    frames,
                    beat=(geo.limit.speed * 1.01, geo.limit.s, geo.fine_path),
                    cover=cover,
                )
            except PlanningError:
                continue
            if alt is None:  # provably not fast enough to be laid (a bound on a piece of it)
                continue
            if alt.limit.speed > geo.limit.speed * 1.01:
                fit, geo = alt_fit, alt
            if geo.limit.speed >= v_req:
                break
    t0 = time.thread_time()  # the fits tried above were timed by their own stages
    path, guide, fine_path = geo.path, geo.guide, geo.fine_path
    s_fine, d1, d2, d3, limit = geo.s_fine, geo.d1, geo.d2, geo.d3, geo.limit
    base_T_lam, tcp_inv = frames
    v = min(v_req, limit.speed)
    limited_by = ""
    if limit.speed < v_req:
        limited_by = f"{AXES[limit.joint]} {limit.kind} at {limit.s * 1e3:.0f} mm"
    ext = proc.extension_length
    s_c0, s_c1 = -ext, path.length + ext
    # the ramps happen on the lifts (the speed is constant from where the roller touches down)
    up = s_fine <= s_c0
    down = s_fine >= s_c1
    warnings: list[str] = [normals_note] if normals_note else []
    ramp_margin = timing.RAMP_MARGIN
    kinds = ("velocity", "acceleration", "jerk")
    for attempt in range(MAX_ATTEMPTS):
        bounds_up = timing.ramp_bounds(d1[up], d2[up], d3[up], v, robot.acc_max, robot.jerk_max, ramp_margin)
        bounds_down = timing.ramp_bounds(d1[down], d2[down], d3[down], v, robot.acc_max, robot.jerk_max, ramp_margin)
        try:
            law = timing.plan_time_law(path.s_start, s_c0, s_c1, path.s_end, v, bounds_up, bounds_down)
        except timing.TimingError as e:
            if attempt == MAX_ATTEMPTS - 1:
                raise PlanningError(name, f"no feasible speed ramp: {e}", kind=Failure.TIME_LAW) from None
            v *= 0.8
            limited_by = limited_by or "speed ramp in the approach/retract"
            continue
        t_tick, s_tick, sd_tick = law.sample(dt)
        t0 = lap("time law", t0)
        q_tick = follow(robot, flange_poses(path, s_tick, base_T_lam, tcp_inv), s_tick, fine_path, name)
        t0 = lap("ticks", t0)
        usage = timing.tick_usage(q_tick, dt, robot.vel_max, robot.acc_max, robot.jerk_max)
        ratio = usage.max(axis=1)  # (3, 6)
        worst = float(ratio.max())
        if worst <= 1.0:
            break
        kind, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        tick = int(np.argmax(usage[kind, :, j]))
        in_ramp = abs(sd_tick[tick] - v) > 1e-6 * v  # accelerating or braking, not cruising
        if in_ramp:  # the ramp's share was too generous: shrink the ramps, keep the speed
            ramp_margin *= RETRY_FACTOR / worst
        else:
            v *= RETRY_FACTOR * worst ** (-1.0 / (kind + 1))
            limited_by = f"{AXES[j]} {kinds[kind]} (4 ms check)"
        warnings.append(
            f"4 ms check found {AXES[j]} at {worst * 100:.1f} % of its {kinds[kind]} "
            f"limit {'in a speed ramp' if in_ramp else 'at constant speed'}; "
            f"{'ramps made gentler' if in_ramp else f'speed reduced to {v:.4f} m/s'}"
        )
    else:
        raise PlanningError(
            name,
            f"the time law exceeds a joint limit at the 4 ms ticks after {MAX_ATTEMPTS} attempts",
            kind=Failure.TIME_LAW,
        )

    phase = np.full(len(s_tick), DEPOSIT, dtype=np.uint8)
    phase[s_tick < 0.0] = APPROACH
    phase[s_tick > path.length] = RETRACT
    laser = np.where(phase == DEPOSIT, sd_tick / v_req, 0.0)
    t0 = time.thread_time()
    closest = _check_collision(collision, course, cell, robot, q_tick, phase, s_tick, t_tick, name)
    t0 = lap("collision", t0)
    sink = None
    beyond = 0.0
    if surface is not None:
        sink, note = roller_sink_note(path, surface, offset, proc)
        if note:
            warnings.append(note)
        lap("roller", t0)
    end_tilt = 0.0
    if cover is not None:
        ends = beyond_data_ends(path, cover)
        beyond = max(ends)
        if source == "reconstructed" and beyond > 0.0:
            # a figure, not a warning: nearly every course of a part ends at the data's edge (the
            # plan report's Normals: line counts them; one warning each drowned the others)
            end_tilt = edge_tilt(path, surface, ends)
    usage = ratio.max(axis=0)
    info = TrajectoryInfo(
        length=path.length,
        duration=float(t_tick[-1]),
        requested_speed=v_req,
        laydown_speed=float(v),
        speed_limited_by=limited_by,
        fit_max_dev=fit.max_dev,
        fit_mean_dev=fit.mean_dev,
        peak_vel_pct=(100 * ratio[0]).tolist(),
        peak_acc_pct=(100 * ratio[1]).tolist(),
        peak_jerk_pct=(100 * ratio[2]).tolist(),
        limiting_joint=AXES[int(np.argmax(usage))],
        branch=guide.branch_name,
        planning_time=time.perf_counter() - t_begin,
        warnings=warnings,
        repairs=[f"{d.kind.value} (line {d.line}): {d.message}" for d in repaired],
        normals_source=source,
        height_correction=height_corr,
        lift_clearance=geo.clearance,
        lift_beyond_data=beyond,
        lift_allowance=path.unknown_allowance,
        edge_tilt=end_tilt,
        roller_sink=sink,
        min_distance=float(closest[0]) if np.isfinite(closest[0]) else None,
        closest_pair=list(closest[1]),
        closest_s=float(s_tick[closest[2]]),
    )
    traj = Trajectory.from_arrays(
        q_tick,
        phase,
        s_tick,
        laser,
        dt=dt,
        robot=robot.name,
        cell=cell.name,
        source=course.source,
        layer=course.layer,
        course=course.course,
        reversed=options.reverse,
        info=info,
    )
    return PlanResult(traj, fit, path, guide, law, s_tick, sd_tick, times, course)


def _check_collision(
    collision: CollisionModel | None,
    course: Course,
    cell: CellConfig,
    robot: RobotModel,
    q: np.ndarray,
    phase: np.ndarray,
    s: np.ndarray,
    t: np.ndarray,
    name: str,
):
    """Every sample of the course against the cell's collision bodies; raises PlanningError with
    the pair, sample, time, arc length and penetration. Returns the closest approach over every
    sample: (distance m, pair names, sample index) (:func:`~layla_planner.collision.closest`:
    within 0.5 mm below 0.1 m, a bound beyond)."""
    from .collision import cell_collision_model, check_samples, contact_mask
    from .placement import MoldBox

    if collision is None:
        collision = cell_collision_model(cell, MoldBox.from_points(course.points, cell), robot)
    contact = contact_mask(phase, s, cell.process.extension_length)
    rep = check_samples(collision, q, contact, stride=COLLISION_STRIDE)  # with the closest pair
    if not rep.ok:
        raise PlanningError(
            name,
            f"collision: {rep.pair[0]} with {rep.pair[1]}",
            rep.index,
            float(s[rep.index]),
            rep.describe(t, s),
            kind=Failure.COLLISION,
        )
    return float(rep.distance), rep.pair, int(rep.closest_index)


#: The loosest deviation the planner ever suggests accepting (m): beyond it a smoothed course is
#: another course, not the designed one.
MAX_ADVISED_DEVIATION = 1e-3


def _jagged_advice(dev: float) -> str:
    """What to do about a fit that deviates ``dev`` (m): never advise more than about 1 mm."""
    if dev <= MAX_ADVISED_DEVIATION:
        return f"If the design allows it, --max-deviation {np.ceil(dev * 1e4) / 10:.1f} accepts the smoothed course"
    return (
        "That is not waypoint noise: check the export (layla check FILE names defects such as "
        "mis-paired columns or height steps) rather than accepting a larger deviation"
    )


@dataclass
class _Geometry:
    path: ToolPath
    guide: JointPath
    fine_path: JointPath
    s_fine: np.ndarray
    d1: np.ndarray
    d2: np.ndarray
    d3: np.ndarray
    limit: timing.SpeedLimit
    clearance: float
    """Smallest TCP height above the mold at the ends of the path, m (see :func:`_check_mold`)."""


def _check_fit(fit: CourseFit, course: Course, options: PlanOptions, proc, max_dev: float, name: str) -> None:
    """Reject a fit that misses the waypoints, turns too tightly or bends too sharply."""
    if fit.max_dev > max_dev:
        worst = int(fit.kept[int(np.argmax(np.linalg.norm(fit.spline(fit.u) - fit.points, axis=1)))])
        if options.reverse:
            worst = len(course.points) - 1 - worst
        # the waypoints themselves turn tighter than a tow can be steered (not noise, not a
        # defect): circles through waypoints a chord apart that noise of 3 σ cannot bend below
        # 0.8 × the steering radius (sagitta 3 σ)
        chord = max(RADIUS_CHORD, float(np.sqrt(8.0 * 3.0 * fit.noise * 0.8 * proc.min_steering_radius)))
        radius, i = waypoint_radius(course.points, chord)
        if radius < 0.8 * proc.min_steering_radius:
            raise PlanningError(
                name,
                "course turns too tightly",
                detail=(
                    f"the waypoints themselves turn at a radius of about {radius * 1e3:.0f} mm near waypoint {i} "
                    f"(line {int(course.lines[i])} of {course.source}), below the "
                    f"{proc.min_steering_radius * 1e3:.0f} mm a tow can be steered (process.min_steering_radius): "
                    f"the smooth course that can be steered deviates {fit.max_dev * 1e3:.2f} mm from them"
                ),
                kind=Failure.SHAPE,
            )
        raise PlanningError(
            name,
            "waypoints too jagged to follow",
            detail=(
                f"the smooth course (no turn tighter than {proc.min_steering_radius:.2f} m) deviates "
                f"{fit.max_dev * 1e3:.2f} mm from waypoint {worst} (line {int(course.lines[worst])} of "
                f"{course.source}), more than the {max_dev * 1e3:.2f} mm allowed; waypoint noise "
                f"≈ {fit.noise * 1e3:.2f} mm. {_jagged_advice(fit.max_dev)}"
            ),
            kind=Failure.SHAPE,
        )
    if fit.max_curvature * proc.min_steering_radius > 1.05:
        raise PlanningError(
            name,
            "course turns too tightly",
            detail=(
                f"even the smoothest fit within the waypoints turns (in the mold's tangent plane) at a "
                f"radius of {1e3 / fit.max_curvature:.0f} mm, below the {proc.min_steering_radius * 1e3:.0f} mm "
                f"a tow can be steered (process.min_steering_radius); the course is "
                f"{fit.u[-1] * 1e3:.0f} mm long with {len(course.points)} waypoints"
            ),
            kind=Failure.SHAPE,
        )
    if fit.max_bend * proc.min_bend_radius > 1.0:
        i = int(fit.kept[int(np.argmin(np.abs(fit.u - fit.u_bend)))])
        i = len(course.points) - 1 - i if options.reverse else i
        raise PlanningError(
            name,
            "course bends too sharply over the mold",
            detail=(
                f"near waypoint {i} (line {int(course.lines[i])} of {course.source}) the smooth course "
                f"bends at a radius of {1e3 / fit.max_bend:.1f} mm, below the {proc.min_bend_radius * 1e3:.0f} mm "
                f"the tool can follow (process.min_bend_radius)"
            ),
            kind=Failure.SHAPE,
        )


def _geometry(
    fit: CourseFit,
    normals,
    surface,
    offset: float,
    cell: CellConfig,
    robot: RobotModel,
    course: Course,
    options: PlanOptions,
    name: str,
    lap,
    frames,
    beat: tuple[float, float, JointPath] | None = None,
    cover=None,
) -> _Geometry | None:
    """Tool path, its checks against the mold, joint path and the constant-speed limit of a fit.
    ``frames``: the laminate frame in the robot base and the inverse TCP transform (4, 4).

    ``beat``: (speed m/s, arc length m, the current fit's fine joint path) when the fit is only
    of use if its speed limit exceeds that speed (a refit). The limit is bounded from above on a
    piece of the fine grid around that arc length (:func:`_may_beat`); when the bound does not
    exceed the speed, None is returned — the fit would not be laid — without the mold checks
    and the fine joint path. The bound is taken first on the current fit's IK branch (its joint
    path as the guide), before the graph search: the refit's path is within the deviation budget
    of the current one, and its search keeps that branch (on every shipped sample); only a bound
    that may beat is taken again, after the search, on the branch the search chose.
    """
    proc = cell.process
    t0 = time.thread_time()
    path = course_tool_path(fit, normals, surface, offset, proc, cover)
    if beat is None:
        clearance = _check_mold(path, surface, offset, fit, course, options, proc, name)
    t0 = lap("path", t0)
    base_T_lam, tcp_inv = frames
    span = path.s_end - path.s_start
    n_fine = int(np.ceil(span / FINE_SPACING)) + 1
    s_fine = np.linspace(path.s_start, path.s_end, n_fine)
    if beat is not None and _may_beat(path, s_fine, beat[2], robot, frames, name, beat[0], beat[1]) is False:
        lap("joint path", t0)
        return None
    # denser where the path turns: at most ~0.15 rad of heading change between search samples
    s_probe = np.linspace(path.s_start, path.s_end, 200)
    turn = float(np.sum(curvature(path, s_probe)) * (s_probe[1] - s_probe[0]))
    n_search = int(np.clip(max(np.ceil(span / SEARCH_SPACING), np.ceil(turn / 0.15)), 12, 400)) + 1
    s_search = np.linspace(path.s_start, path.s_end, n_search)
    try:
        guide = search(robot, flange_poses(path, s_search, base_T_lam, tcp_inv), s_search, cell.home(), name)
    except PlanningError as e:
        raise _with_waypoint(e, fit, course, options.reverse) from None
    t0 = lap("search", t0)
    if beat is not None:
        may = _may_beat(path, s_fine, guide, robot, frames, name, beat[0], beat[1])
        t0 = lap("joint path", t0)
        if not may:
            return None
        clearance = _check_mold(path, surface, offset, fit, course, options, proc, name)
        t0 = lap("path", t0)
    try:
        q_fine = follow(robot, flange_poses(path, s_fine, base_T_lam, tcp_inv), s_fine, guide, name)
    except PlanningError as e:
        raise _with_waypoint(e, fit, course, options.reverse) from None
    fine_path = JointPath(s_fine, q_fine, guide.branch, guide.shifts)
    d1, d2, d3 = timing.path_derivatives(s_fine, q_fine)
    limit = timing.max_constant_speed(s_fine, d1, d2, d3, robot.vel_max, robot.acc_max, robot.jerk_max)
    lap("joint path", t0)
    return _Geometry(path, guide, fine_path, s_fine, d1, d2, d3, limit, clearance)


def _may_beat(
    path: ToolPath, s_fine: np.ndarray, guide: JointPath, robot: RobotModel, frames, name: str, speed: float, s: float
) -> bool | None:
    """False when the constant-speed limit of the fine joint path on ``s_fine`` (m) on the
    guide's branch is provably at most ``speed`` (m/s): bounded on the samples within
    :data:`BOUND_WINDOW` of arc length ``s`` (m), whose joint values and derivatives are those
    of the whole grid (the same poses, IK and stencils; the limit is the minimum over all
    samples). None when their IK already fails on that branch (the whole grid's would too),
    True when the bound exceeds the speed."""
    if len(s_fine) <= 2 * BOUND_WINDOW:
        return True
    i = int(np.searchsorted(s_fine, s))
    piece = s_fine[max(i - BOUND_WINDOW, 0) : i + BOUND_WINDOW + 1]
    try:
        q_piece = follow(robot, flange_poses(path, piece, *frames), piece, guide, name)
    except PlanningError:
        return None
    d1, d2, d3 = timing.path_derivatives(piece, q_piece, h=s_fine[1] - s_fine[0])
    inner = slice(2, -2)  # the two samples at each end of the piece lack the grid's stencils
    bound = timing.max_constant_speed(
        piece[inner], d1[inner], d2[inner], d3[inner], robot.vel_max, robot.acc_max, robot.jerk_max
    )
    return bound.speed > speed


def course_tool_path(fit: CourseFit, normals, surface, offset: float, proc, cover=None) -> ToolPath:
    """The tool path the planner lays a fitted course on (``cell.process``: extensions, lifts
    and their height with the planner's margin), on ``surface`` at ``offset`` when given.
    ``cover``: the height field whose data say where the mold is known (default: ``surface``);
    beyond that area the lifts rise by :func:`~layla_planner.geometry.unknown_allowance`."""
    return build_tool_path(
        fit,
        normals,
        proc.extension_length,
        np.radians(proc.lift_angle_deg),
        proc.lift_length,
        surface=surface,
        offset=offset,
        lift_height=LIFT_MARGIN * proc.lift_height,
        cover=cover if cover is not None else surface,
    )


def _check_mold(
    path: ToolPath, surface, offset: float, fit: CourseFit, course: Course, options: PlanOptions, proc, name: str
) -> float:
    """The roller fits the mold along the course, and the approach and retract clear it.
    Returns the lift clearance: the smallest height (m) of the TCP above the mold at the two
    ends of the path (the lift height without a surface)."""
    s = np.linspace(0.0, path.length, max(int(path.length / 2e-3), 8))
    n = path.normal(s)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    kn = np.sum(path.position(s, 2) * n, axis=1)  # > 0: concave, the mold curves up towards the tool
    i = int(np.argmax(kn))
    if kn[i] * proc.roller_radius > 1.0:
        raise _with_waypoint(
            PlanningError(
                name,
                "mold too concave for the roller",
                None,  # the place is an arc length of the path, not a 4 ms sample
                float(s[i]),
                f"at arc length {s[i] * 1e3:.1f} mm the mold is concave along the course at a radius of "
                f"{1e3 / kn[i]:.1f} mm, tighter than the "
                f"{proc.roller_radius * 1e3:.0f} mm roller (process.roller_radius)",
                kind=Failure.MOLD,
            ),
            fit,
            course,
            options.reverse,
        )
    if surface is None:
        return path.lift_height
    ext = proc.extension_length
    s_app = np.linspace(path.s_start, -ext, 60)
    s_ret = np.linspace(path.length + ext, path.s_end, 60)
    # one projection for both lifts (each costs a few Gauss-Newton steps, whatever its size)
    d_both = surface.signed_distance(path.position(np.concatenate((s_app, s_ret))), offset)
    for label, d, end in (("approach", d_both[:60], 0), ("retract", d_both[60:], -1)):
        if d.min() < -0.05e-3 or d[end] < proc.lift_height:
            raise PlanningError(
                name,
                f"the {label} does not clear the mold",
                detail=(
                    f"the tool is {d[end] * 1e3:.1f} mm above the mold at the end of the {label} "
                    f"(closest {d.min() * 1e3:.1f} mm), less than the {proc.lift_height * 1e3:.0f} mm "
                    f"required (process.lift_height): a mold that rises beyond the course end?"
                ),
                kind=Failure.MOLD,
            )
    return float(min(d_both[0], d_both[-1]))


def lift_beyond_data(path: ToolPath, surface) -> float:
    """How far (xy, m) the approach or the retract runs beyond the area the surface was fitted to
    (the file's waypoints, or a mesh's samples: :meth:`~layla_planner.surface.HeightField.covered`):
    from where it leaves that area to its farthest point outside it; 0 when it stays inside.
    Beyond it the clearance is measured on the fit's linear continuation, not on the mold."""
    return max(beyond_data_ends(path, surface))


def beyond_data_ends(path: ToolPath, surface) -> tuple[float, float]:
    """:func:`lift_beyond_data` of the approach and of the retract (m)."""
    worst = [0.0, 0.0]
    # both ends' samples in one evaluation and one look-up (each point's values are its own)
    both = path.position(np.concatenate((np.linspace(0.0, path.s_start, 60), np.linspace(path.length, path.s_end, 60))))
    cov_both = surface.covered(both[:, :2])
    for end in (0, 1):
        p, cov = both[60 * end : 60 * end + 60], cov_both[60 * end : 60 * end + 60]
        if cov.all():
            continue
        k = int(np.argmin(cov))  # the first sample outside, from the course end outwards
        border = p[max(k - 1, 0), :2]
        worst[end] = float(np.linalg.norm(p[k:, :2] - border, axis=1).max())
    return worst[0], worst[1]


#: A reconstructed surface is fitted from one side only near a course end at the edge of the
#: waypoints: its normal there is uncertain by about the mold's bending over this distance (m,
#: the data area's radius), said (the plan report's Normals: line) within this distance of the
#: end (m) when it exceeds 1°.
EDGE_TILT_DEPTH = 0.020


def edge_tilt(path: ToolPath, surface, ends: tuple[float, float]) -> float:
    """How far (rad) the roller may tilt off the mold near a course end that lies at the edge of
    the waypoints (``ends``: :func:`beyond_data_ends`, > 0 there) of a reconstructed ``surface``:
    its P-spline, continued linearly past the data, flattens towards that edge, so the normal
    there is uncertain by about κ·R — κ the sharpest principal curvature over the last R of the
    deposit at that end, R :data:`~layla_planner.surface.COVER_RADIUS` (on analytic molds the
    measured end tilts were 1–7°, all below this; a small-angle estimate, beyond some 10° it says
    only that the normal is not known). The tests' 1° cannot be promised there from the data; a
    mesh gives it. The plan report counts the courses above 1° (its Normals: line)."""
    from .surface import COVER_RADIUS

    r = min(COVER_RADIUS, path.length)
    s = np.concatenate([np.linspace(a, a + r, 7) for a, b in zip((0.0, path.length - r), ends) if b > 0.0])
    kappa = float(np.abs(surface.principal_curvatures(path.position(s))).max())
    return kappa * COVER_RADIUS


def roller_sink_note(path: ToolPath, surface, offset: float, proc) -> tuple[float, str]:
    """How deep the roller would be in the mold outside its contact patch, from the start of the
    approach to the end of the retract (:func:`~layla_planner.roller.roller_sink` every
    :data:`~layla_planner.roller.STEP` of arc length): (depth m, a warning when deeper than
    ``process.roller_compliance``, else '')."""
    from .geometry import tcp_frames
    from .roller import STEP, roller_sink

    s = np.linspace(path.s_start, path.s_end, max(int((path.s_end - path.s_start) / STEP) + 1, 8))
    frames = tcp_frames(path, s)
    sink = roller_sink(surface, offset, frames, proc.roller_radius, proc.roller_width)
    if sink.depth <= proc.roller_compliance:
        return sink.depth, ""
    T = frames[sink.index]
    kn = float(surface.normal_curvature(T[:3, 3][None], T[:3, 1][None])[0])  # across the course
    why = f": the mold is concave across the course there (radius {1e3 / kn:.0f} mm)" if kn > 1e-3 else ""
    at = float(s[sink.index])
    # beyond the course's ends the roller is over the mold where the file has no waypoint of this
    # course (a reconstructed surface there is its fit's continuation)
    end = " (in the approach, before the first waypoint)" if at < 0.0 else ""
    end = " (in the retract, after the last waypoint)" if at > path.length else end
    return sink.depth, (
        f"the {proc.roller_width * 1e3:.0f} mm roller would be {sink.depth * 1e3:.2f} mm inside the mold "
        f"{sink.where()} at arc length {at * 1e3:.1f} mm{end}, outside its contact patch and deeper "
        f"than the {proc.roller_compliance * 1e3:.1f} mm its rubber gives (process.roller_compliance){why}"
    )


#: A six-column course laid on a mesh: its normals and the mesh's may differ this much (rad)
#: before the plan says so.
NORMALS_AGREE = np.radians(1.0)


def _normals_against(given: np.ndarray, mesh: np.ndarray, course: Course, reverse: bool, what: str) -> str:
    """A warning (or '') when a six-column course's normals ``given`` (N, 3) differ from the
    mold's at its waypoints ``mesh`` (N, 3, unit; in the order planned) by more than
    :data:`NORMALS_AGREE`: the course is laid on the mold — its mesh (it describes the mold past
    the course too, where the lifts go: the file's curve continued on its own ran a wavy mold's
    lifts 4–6 mm into its mesh), or the plane every waypoint of the file lies in (``what``: "mold
    mesh", "flat mold") — so a file and a mold that disagree are worth a look."""
    g = given / np.linalg.norm(given, axis=1, keepdims=True)
    ang = np.arccos(np.clip(np.sum(g * mesh, axis=1), -1.0, 1.0))
    i = int(np.argmax(ang))
    if ang[i] <= NORMALS_AGREE:
        return ""
    idx = len(given) - 1 - i if reverse else i
    line = f" (line {int(course.lines[idx])} of {course.source})" if course.lines is not None else ""
    return (
        f"the file's normals differ from the {what}'s by up to {np.degrees(ang[i]):.1f}° (waypoint {idx}{line}); "
        f"the course is laid on the {what.split()[-1]}, the roller along its normal"
    )


def _with_waypoint(e: PlanningError, fit: CourseFit, course: Course, reverse: bool) -> PlanningError:
    """Add the nearest given waypoint (index and file line) to a planning error."""
    if e.s is None:
        return e
    if e.s < 0.0:
        where = "in the approach before the first waypoint"
    elif e.s > fit.u[-1]:
        where = "in the retract after the last waypoint"
    else:
        i = int(np.argmin(np.abs(fit.u - e.s)))
        idx = int(fit.kept[i])
        if reverse:
            idx = len(course.points) - 1 - idx
        line = int(course.lines[idx]) if course.lines is not None and len(course.lines) > idx else None
        where = f"near waypoint {idx}" + (f" (line {line} of {course.source})" if line else "")
    return PlanningError(e.course, e.reason, e.index, e.s, f"{where}; {e.detail}" if e.detail else where, kind=e.kind)
