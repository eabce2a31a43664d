"""Collision model of the cell (#16): known geometry is found with the right pair, the shipped
laminates' courses are clear, and the NumPy screen agrees with coal."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numpy as np
import pytest

from layla_planner.cell import CollisionConfig, ConfigError, Obstacle, default_cell, load_cell
from layla_planner.collision import (
    CLOSEST_TOL,
    _lower_bounds,
    closest,
    _segments,
    cell_collision_model,
    check_samples,
    contact_mask,
    sample_distances,
)
from layla_planner.kinematics import fk_tcp, joint_frames
from layla_planner.laminate import index_laminate
from layla_planner.pathsearch import PlanningError
from layla_planner.placement import MoldBox, Placement, course_as_laid, resolve_stacking
from layla_planner.planner import plan_course
from layla_planner.transfer import TransferError, plan_clear_transfer, plan_transfer, transfer_limits

DATA = Path(__file__).resolve().parents[1] / "layla_planner" / "data" / "laminates"
DEMO = DATA / "demo.txt"
CELL = default_cell()
ROBOT = CELL.robot_model()


def _with(cell, **kw):
    return msgspec.structs.replace(cell, **kw)


def _demo_box():
    return MoldBox.from_index(index_laminate(DEMO), CELL, Placement())


def test_numpy_distances_agree_with_coal_through_pinocchio():
    """The vectorised distances equal coal's on the pinocchio GeometryModel (its own FK and
    placements) at random configurations, every pair: the model and the screen are one."""
    import pinocchio as pin

    rng = np.random.default_rng(3)
    q = rng.uniform(ROBOT.lower, ROBOT.upper, size=(40, 6))
    q[1] = np.radians([0.0, -90.0, 155.0, 0.0, 90.0, 0.0])  # folded: the head in the carousel
    # a tilted obstacle box (base frame) round the TCP at the first pose: boxes are penetrated too
    tip = fk_tcp(ROBOT, q[0], CELL.tcp_matrix())[:3, 3]
    cell = _with(
        CELL,
        obstacle=[
            Obstacle("post", [1.0, -1.2, 0.0, 1.3, -0.9, 1.6]),
            Obstacle("crate", [float(x) for x in (*(tip - 0.2), *(tip + 0.2))]),
        ],
    )
    cm = cell_collision_model(cell, _demo_box(), ROBOT)
    ds, db = _lower_bounds(cm, *_segments(cm, q))
    model, gm = ROBOT.pin_model, cm.geometry
    data, gd = model.createData(), pin.GeometryData(gm)
    C = len(cm.capsules)
    for k in range(len(q)):
        pin.updateGeometryPlacements(model, data, gm, gd, q[k])
        pin.computeDistances(gm, gd)
        ref = {
            (gm.collisionPairs[i].first, gm.collisionPairs[i].second): gd.distanceResults[i].min_distance
            for i in range(len(gm.collisionPairs))
        }
        for p, (a, b) in enumerate(cm.self_pairs):
            assert ds[k, p] == pytest.approx(ref[(a, b)], abs=1e-6)
        for p, (a, b) in enumerate(cm.box_pairs):
            d = ref[(a, C + b)]
            if d > 0:
                assert db[k, p] == pytest.approx(d, abs=1e-6)
            else:  # overlapping: coal's depth is the translation apart, ours the deepest point's
                assert d - 1e-6 <= db[k, p] <= 1e-9
    assert (ds < 0).any() and (db < 0).any() and (db > 0).any()  # random poses do collide


def test_box_bounds_below_the_cutoff_are_exact_and_beyond_it_never_above():
    """The capsule–box screen (the midpoint's distance less half the segment, and the segment's
    bounding box in the box's frame) never exceeds coal's distance, tilted boxes and segments
    through them included; where it is below the cutoff it is the exact distance."""
    import coal

    from layla_planner.collision import _box_bounds, _capsule_transform

    rng = np.random.default_rng(11)
    q = rng.uniform(ROBOT.lower, ROBOT.upper, size=(60, 6))
    tip = fk_tcp(ROBOT, q[0], CELL.tcp_matrix())[:3, 3]
    cell = _with(CELL, obstacle=[Obstacle("crate", [float(x) for x in (*(tip - 0.3), *(tip + 0.3))])])
    cm = cell_collision_model(cell, _demo_box(), ROBOT)
    P0, P1 = _segments(cm, q)
    bound = _box_bounds(cm, P0, P1, -np.inf, None)  # bounds only, nothing measured
    exact = _box_bounds(cm, P0, P1, 0.3, None)
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    gm = cm.geometry
    C = len(cm.capsules)
    n_exact = 0
    for k in range(len(q)):
        for p, (a, b) in enumerate(cm.box_pairs):
            box = cm.boxes[b]
            res.clear()
            d = coal.distance(
                gm.geometryObjects[int(a)].geometry,
                _capsule_transform(P0[k, a], P1[k, a]),
                gm.geometryObjects[C + int(b)].geometry,
                coal.Transform3s(box.R, box.c),
                req,
                res,
            )
            if d > 0:
                assert bound[k, p] <= d + 1e-9
                if exact[k, p] < 0.3:
                    assert exact[k, p] == pytest.approx(d, abs=1e-6)
                    n_exact += 1
            else:
                assert bound[k, p] <= 1e-9
    assert n_exact >= 10 and (bound < exact - 1e-3).any()


def _crate_on_transfer():
    """The demo's transfer home → course 1/6's start (straight in joint space) and a 0.1 m crate
    centred on the head's axis 0.3 m above the TCP at its middle sample."""
    idx = index_laminate(DEMO)
    traj = plan_course(course_as_laid(idx, 1, 6, CELL), CELL, ROBOT).trajectory
    q = plan_transfer(CELL.home(), traj.q_array()[0], transfer_limits(ROBOT, CELL.transfer), 0.004)
    k = len(q) // 2
    tip = fk_tcp(ROBOT, q[k], CELL.tcp_matrix())
    return traj, q, k, tip[:3, 3] - 0.3 * tip[:3, 2], tip


def _assert_clear_every_sample(cm, q, clearance):
    """coal (through check_samples with the margin set to the clearance) at every 4 ms sample."""
    rep = check_samples(dataclasses.replace(cm, margin=clearance), q)
    assert rep.ok, rep.describe()
    d, _ = sample_distances(cm, q)
    assert d.min() >= clearance - 1e-9
    return rep


def test_box_on_a_transfer_path_is_found_with_the_pair_and_the_transfer_goes_round_it():
    traj, q, k, mid_head, _ = _crate_on_transfer()
    box = _demo_box()
    lim = transfer_limits(ROBOT, CELL.transfer)
    assert check_samples(cell_collision_model(CELL, box, ROBOT), q).ok  # clear without the crate
    crate = [float(x) for x in (*(mid_head - 0.05), *(mid_head + 0.05))]
    cell = _with(CELL, obstacle=[Obstacle("crate", crate)])
    cm = cell_collision_model(cell, box, ROBOT)
    rep = check_samples(cm, q)
    assert not rep.ok
    assert rep.pair == ("head", "obstacle 'crate'")
    assert 0 < rep.index <= k and rep.distance < 0
    # the 4 ms sample before is clear: the first contact, not some later one
    assert check_samples(cm, q[: rep.index]).ok

    mc = cell.safety.min_clearance
    assert mc == 0.02
    t = plan_clear_transfer(
        CELL.home(),
        traj.q_array()[0],
        lim,
        0.004,
        robot=ROBOT,
        tcp=CELL.tcp_matrix(),
        box=box,
        collision=cm,
        min_clearance=mc,
    )
    assert t.kind == "raised" and t.vias >= 1
    assert np.array_equal(t.q[-1], traj.q_array()[0]) and len(t.waypoints) > 2
    _assert_clear_every_sample(cm, t.q, mc)
    assert t.closest == ("roller", "obstacle 'crate'") and mc <= t.clearance < 0.1  # round it, not far off
    # within the transfer limits at every tick (rest-to-rest ruckig segments through the vias)
    v = np.abs(np.diff(np.concatenate((CELL.home()[None], t.q)), axis=0)) / 0.004
    assert (v <= lim.vmax * (1 + 1e-6)).all()

    # the daemon's worker re-routes it the same way before streaming
    from layla_daemon import prepare

    spec = prepare.robot_spec(ROBOT)
    tail = np.repeat(CELL.home()[None], 3, axis=0)
    args = (spec, lim, 0.004, CELL.home(), traj.q_array()[0], box, CELL.tcp_matrix(), tail, CELL.home(), None)
    qd = prepare.checked_transfer(*args, cell)
    _assert_clear_every_sample(cm, qd, mc)
    # a crate round the course's start: no route there; refused with the pair and where
    s0 = fk_tcp(ROBOT, traj.q_array()[0], CELL.tcp_matrix())[:3, 3]
    big = _with(CELL, obstacle=[Obstacle("crate", [float(x) for x in (*(s0 - 0.3), *(s0 + 0.3))])])
    with pytest.raises(TransferError, match=r"at its target .* collides with obstacle 'crate': penetration"):
        prepare.checked_transfer(*args, big)


def test_a_transfer_closer_than_the_minimum_clearance_is_lifted_until_it_keeps_it():
    """A crate beside the head's path, 5–15 mm from it: no collision, but under
    ``safety.min_clearance``: re-routed to keep it; with the clearance 0 the direct move stays."""
    traj, q, k, mid_head, tip = _crate_on_transfer()
    box = _demo_box()
    lim = transfer_limits(ROBOT, CELL.transfer)
    side = np.cross(tip[:3, 2], fk_tcp(ROBOT, q[k + 5], CELL.tcp_matrix())[:3, 3] - tip[:3, 3])
    side /= np.linalg.norm(side)

    def crate_at(off):
        c = mid_head + off * side
        return _with(CELL, obstacle=[Obstacle("crate", [float(x) for x in (*(c - 0.05), *(c + 0.05))])])

    lo, hi = 0.0, 0.5  # bisect the offset where the straight transfer passes 10 mm from the crate
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        d, _ = sample_distances(cell_collision_model(crate_at(mid), box, ROBOT), q)
        lo, hi = (mid, hi) if d.min() < 0.01 else (lo, mid)
    cell = crate_at(hi)
    cm = cell_collision_model(cell, box, ROBOT)
    d, j = sample_distances(cm, q)
    assert 0.005 < d.min() < 0.015 and cm.pair_of(int(j[np.argmin(d)]))[1] == "obstacle 'crate'"
    assert check_samples(cm, q).ok  # not a collision
    kw = dict(robot=ROBOT, tcp=CELL.tcp_matrix(), box=box, collision=cm)
    t = plan_clear_transfer(CELL.home(), traj.q_array()[0], lim, 0.004, **kw, min_clearance=0.02)
    assert t.kind == "raised"
    _assert_clear_every_sample(cm, t.q, 0.02)
    direct = plan_clear_transfer(CELL.home(), traj.q_array()[0], lim, 0.004, **kw, min_clearance=0.0)
    # the closest approach: a distance at a sample, no sample closer by more than CLOSEST_TOL
    assert direct.kind == "direct" and d.min() - 1e-12 <= direct.clearance <= d.min() + CLOSEST_TOL


def test_tall_obstacle_in_the_forearms_way_fails_the_course_naming_the_pair():
    idx = index_laminate(DEMO)
    course = course_as_laid(idx, 1, 7, CELL)
    traj = plan_course(course, CELL, ROBOT).trajectory
    q = traj.q_array()
    k = len(q) // 2
    T4 = joint_frames(ROBOT, q[k])[0, 3]  # link_4 frame (after A4)
    p = T4[:3, :3] @ np.array([0.7, 0.0, 0.0]) + T4[:3, 3]  # on the forearm, 0.7 m from A4
    # a column from the floor to 5 cm above the forearm's axis there
    column = [float(x) for x in (p[0] - 0.05, p[1] - 0.05, 0.0, p[0] + 0.05, p[1] + 0.05, p[2] + 0.05)]
    cell = _with(CELL, obstacle=[Obstacle("column", column)])
    cm = cell_collision_model(cell, _demo_box(), ROBOT)
    with pytest.raises(PlanningError) as err:
        plan_course(course, cell, ROBOT, collision=cm)
    e = err.value
    assert e.reason == "collision: link_4 with obstacle 'column'"
    assert e.index is not None and e.index <= k and e.s is not None
    assert "t = " in str(e) and "arc length" in str(e) and "penetration" in str(e)
    # the daemon's worker refuses the course planned without the column (as a stale plan would be)
    from layla_daemon import prepare

    spec = prepare.robot_spec(ROBOT)
    tail = np.repeat(CELL.home()[None], 3, axis=0)
    lim = transfer_limits(ROBOT, CELL.transfer)
    tail = np.repeat(q[:1], 3, axis=0)  # the robot already at the course start: no transfer to it
    args = (spec, lim, 0.004, q[0], q, traj.s_array(), _demo_box(), CELL.tcp_matrix(), tail, CELL.home(), None)
    prepare.course_transfer(*args, CELL, traj.phase_array())  # streamable in the cell without it
    # (the column stands where the forearm is from the course's first sample: the transfer ending
    # there is refused first, naming the pair and the pose)
    with pytest.raises(
        TransferError,
        match=r"no clear transfer: at its start \(A1..A6 = \[.*\]°\) link_4 collides with obstacle 'column': "
        r"penetration [\d.]+ mm",
    ):
        prepare.course_transfer(*args, cell, traj.phase_array())


def _oracle_distance(a0, a1, ra, b0, b1, rb, n=2001):
    """Capsule distance by brute force: dense points on both axes."""
    u = np.linspace(0.0, 1.0, n)[:, None]
    pa, pb = a0 + u * (a1 - a0), b0 + u * (b1 - b0)
    step = 4000
    best = np.inf
    for i in range(0, n, step):
        best = min(best, float(np.min(np.linalg.norm(pa[i : i + step, None] - pb[None], axis=-1))))
    return best - ra - rb


def test_self_collision_of_the_folded_wrist_is_found():
    """A5 folds the head back onto the forearm: with a bulky head (0.2 m radius) it hits link_4
    at the A5 limit (125°); the brute-force distance of the two capsules agrees. The default head clears the
    forearm there."""
    q_fold = np.radians([0.0, -90.0, 90.0, 0.0, 125.0, 0.0])
    bulky = _with(CELL, collision=CollisionConfig(head_radius=0.2, head_start=0.15))
    cm = cell_collision_model(bulky, None, ROBOT)
    rep = check_samples(cm, q_fold[None])
    assert not rep.ok and rep.pair == ("link_4", "head")
    P0, P1 = _segments(cm, q_fold[None])
    names = [c.name for c in cm.capsules]
    i4, ih = names.index("link_4"), names.index("head")
    ref = _oracle_distance(P0[0, i4], P1[0, i4], 0.12, P0[0, ih], P1[0, ih], 0.2)
    assert ref < 0 and rep.distance == pytest.approx(ref, abs=2e-3)
    # the straight wrist is clear; the default head is clear even at the A5 limit
    assert check_samples(cm, np.radians([[0.0, -90.0, 90.0, 0.0, 0.0, 0.0]])).ok
    default = check_samples(cell_collision_model(CELL, None, ROBOT), np.radians([[0.0, -90.0, 90.0, 0.0, 125.0, 0.0]]))
    assert default.ok and default.pair == ("link_4", "head") and 0 < default.distance < 0.06
    # the forearm folded down (A3 at its +155° limit), the wrist bent: the head in the carousel
    folded = check_samples(cell_collision_model(CELL, None, ROBOT), np.radians([[0.0, -90.0, 155.0, 0.0, 90.0, 0.0]]))
    assert not folded.ok and folded.pair == ("link_1", "head") and folded.distance < -0.1


@pytest.mark.parametrize("name,layer", [("demo", None), ("ExampleAndreFlat", 1)])
def test_no_false_positive_on_shipped_laminates(name, layer):
    """Every course (demo) / every course of layer 1 (ExampleAndreFlat) in the reference cell:
    planned with the file's mold box, clear at every sample, with a margin of centimetres."""
    idx = index_laminate(DATA / f"{name}.txt")
    box = MoldBox.from_index(idx, CELL, Placement())
    cm = cell_collision_model(CELL, box, ROBOT)
    stacking = resolve_stacking(idx, CELL)
    entries = idx.entries if layer is None else idx.select(layer)
    closest = np.inf
    for e in entries:
        traj = plan_course(
            course_as_laid(idx, e.layer, e.course, CELL, stacking=stacking), CELL, ROBOT, collision=cm
        ).trajectory
        rep = check_samples(
            cm, traj.q_array(), contact_mask(traj.phase_array(), traj.s_array(), CELL.process.extension_length)
        )
        assert rep.ok
        closest = min(closest, rep.distance)
    assert 0.02 < closest < 0.2  # the head rides 50 mm above the table: measured, not skipped


def test_cell_file_obstacles_are_checked(tmp_path):
    f = tmp_path / "cell.toml"
    f.write_text('[[obstacle]]\nname = "creel"\nframe = "laminate"\nbox = [0.1, 0.1, 0.2, 0.3, 0.3, 0.5]\n')
    cfg = load_cell(f)
    assert cfg.obstacle == [Obstacle("creel", [0.1, 0.1, 0.2, 0.3, 0.3, 0.5], "laminate")]
    cm = cell_collision_model(cfg, None, ROBOT)
    ob = next(b for b in cm.boxes if b.name == "obstacle 'creel'")
    # the laminate frame is turned 180° about z: the box centre lands at origin − (0.2, 0.2)
    assert ob.c == pytest.approx(np.array([0.8333 - 0.2, -1.4667 - 0.2, 0.525 + 0.35]))
    f.write_text('[[obstacle]]\nname = "creel"\nframe = "floor"\nbox = [0, 0, 0, 1, 1, 1]\n')
    with pytest.raises(ConfigError, match=r"cell.toml: obstacle 1 \('creel'\): `frame` = 'floor'"):
        load_cell(f)
    f.write_text('[[obstacle]]\nname = "creel"\nbox = [0, 0, 0, 1, -1, 1]\n')
    with pytest.raises(ConfigError, match="each max above its min"):
        load_cell(f)


def _hill_mold(height: float, centre, width: float = 0.06):
    """A mold plate (laminate z = 0) with a smooth hill z = height · exp(−r²/width²) at
    ``centre`` (laminate xy), fitted as the planner fits a mesh (a quintic height field), and
    the mold box round it."""
    from layla_planner.placement import MoldBox
    from layla_planner.surface import fit_height_field

    g = np.stack(np.meshgrid(np.arange(-0.1, 0.55, 0.005), np.arange(-0.45, 0.55, 0.005), indexing="ij"), -1)
    g = g.reshape(-1, 2)
    z = height * np.exp(-np.sum((g - centre) ** 2, axis=1) / width**2)
    hf = fit_height_field(np.column_stack((g, z)), spacing=0.02, margin=0.0)
    return hf, MoldBox(np.array([-0.1, -0.45, 0.0]), np.array([0.55, 0.55, height]), 0.0, CELL.laminate_matrix())


def test_a_tall_mold_in_the_forearms_way_fails_the_course_naming_the_pair():
    """The mold's surface is a body (not its bounding box): a 1 m hill of the mold where the
    forearm passes fails the course with link_4 against the mold surface; a 0.3 m hill at the
    same place (the forearm 0.7 m above it) lets it pass, the head measured above the flat part."""
    idx = index_laminate(DEMO)
    course = course_as_laid(idx, 1, 7, CELL)
    traj = plan_course(course, CELL, ROBOT).trajectory
    q = traj.q_array()
    k = len(q) // 2
    T4 = joint_frames(ROBOT, q[k])[0, 3]
    p = CELL.laminate_matrix()[:3, :3].T @ (
        T4[:3, :3] @ np.array([0.7, 0.0, 0.0]) + T4[:3, 3] - CELL.laminate_matrix()[:3, 3]
    )
    assert np.hypot(*(p[:2] - course.points[:, :2]).T).min() > 0.3  # the hill is well off the course
    hf, box = _hill_mold(float(p[2]) + 0.05, p[:2])
    cm = cell_collision_model(CELL, box, ROBOT, surface=hf)
    assert "mold" not in [b.name for b in cm.boxes]  # the surface replaces the bounding box
    with pytest.raises(PlanningError) as err:
        plan_course(course, CELL, ROBOT, collision=cm)
    assert err.value.reason == "collision: link_4 with mold surface"
    assert "penetration" in str(err.value)
    low_hf = type(hf)(hf.tx, hf.ty, hf.coef * 0.3 / (float(p[2]) + 0.05))
    low_box = type(box)(box.lo, np.array([*box.hi[:2], 0.3]), 0.0, box.base_T_laminate)
    cm_low = cell_collision_model(CELL, low_box, ROBOT, surface=low_hf)
    rep = check_samples(cm_low, q, contact_mask(traj.phase_array(), traj.s_array(), CELL.process.extension_length))
    assert rep.ok and rep.pair == ("head", "mold surface")
    assert 0.03 < rep.distance <= 0.05 + 1e-9  # the head housing ends 50 mm above the TCP on the plate


def _poses_over(centre_lam, rng, n, lo=(-0.35, -0.45, -0.3), hi=(0.3, 0.45, 0.3), tilt=0.0):
    """n joint configurations with the TCP around ``centre_lam`` (laminate frame), tool down,
    tilted up to ``tilt`` rad."""
    from scipy.spatial.transform import Rotation

    from layla_planner.kinematics import ik_branch

    centre = CELL.laminate_matrix() @ np.array([*centre_lam, 1.0])
    qs = []
    while len(qs) < n:
        T = np.eye(4)
        ax = rng.normal(size=3)
        tilt_R = Rotation.from_rotvec(ax / np.linalg.norm(ax) * rng.uniform(0, tilt)).as_matrix()
        T[:3, :3] = tilt_R @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = centre[:3] + rng.uniform(lo, hi)
        sol, ok = ik_branch(ROBOT, (T @ np.linalg.inv(CELL.tcp_matrix()))[None], 0)
        if ok[0] and ROBOT.within_limits(sol[0], 1e-9):
            qs.append(sol[0])
    return np.array(qs)


def test_mold_surface_distances_are_lower_bounds_of_the_true_ones():
    """Random poses over the hill mold: the surface body's lower bound of every capsule's distance
    never exceeds the true one (600 axis points against a 1.5 mm point cloud of the surface within
    0.3 m, which overestimates by at most 1.1 + 0.4 mm; up to 0.2 m), its upper bound never goes
    below it, and they are negative where the capsule's axis is inside the mold."""
    from scipy.spatial import cKDTree

    from layla_planner.collision import _surface_bounds

    hf, box = _hill_mold(0.5, np.array([0.25, 0.0]), width=0.1)
    cm = cell_collision_model(CELL, box, ROBOT, surface=hf)
    sb = cm.surface
    q = _poses_over((0.25, 0.05, 0.3), np.random.default_rng(5), 30, tilt=0.5)
    P0, P1 = _segments(cm, q)
    lb, ub = _surface_bounds(cm, P0, P1)
    T = sb.T
    u = np.linspace(0.0, 1.0, 600)[:, None]
    close = 0
    trees = {}
    for n, c in enumerate(cm.surf_caps):
        r = cm.capsules[c].radius
        for i in range(len(q)):
            a, b = (P0[i, c] - T[:3, 3]) @ T[:3, :3], (P1[i, c] - T[:3, 3]) @ T[:3, :3]
            if lb[i, n] > 0.25:
                continue  # far: not measured exactly
            pts = a + u * (b - a)
            inside = np.all((pts[:, :2] >= sb.lo) & (pts[:, :2] <= sb.hi), axis=1)
            below = inside & (pts[:, 2] < hf.height(pts[:, :2]))
            if below.any():
                assert lb[i, n] < 0.0
                continue
            # the surface near the axis at 1 mm (the whole of it at 4 mm first)
            key = tuple(np.round(pts.mean(axis=0)[:2], 1))
            if key not in trees:
                lo_, hi_ = np.maximum(sb.lo, np.array(key) - 0.3), np.minimum(sb.hi, np.array(key) + 0.3)
                g = np.stack(
                    np.meshgrid(*(np.arange(lo_[d], hi_[d] + 1e-9, 0.0015) for d in (0, 1)), indexing="ij"), -1
                )
                g = g.reshape(-1, 2)
                trees[key] = cKDTree(np.column_stack((g, hf.height(g))))
            true = float(trees[key].query(pts)[0].min()) - r
            if true > 0.2:
                continue  # beyond the local cloud's reach
            assert lb[i, n] <= true + 1e-9, (cm.capsules[c].name, i, lb[i, n], true)
            assert ub[i, n] >= true - 1.6e-3, (cm.capsules[c].name, i, ub[i, n], true)
            close += true < 0.15
    assert close >= 5


def _motion_through(qs: np.ndarray, per: int) -> np.ndarray:
    """A smooth joint motion (4 ms samples) through the configurations qs, ``per`` samples from
    each to the next (cosine blend: at rest at each)."""
    t = 0.5 - 0.5 * np.cos(np.pi * np.arange(per) / per)
    return np.concatenate([a + t[:, None] * (b - a) for a, b in zip(qs[:-1], qs[1:])] + [qs[-1:]])


def test_the_fast_check_agrees_with_every_pair_measured_at_every_sample_over_a_steep_hill():
    """Motions over the steep hill mold (0.5 m, where the surface's own bounds are weak and coal's
    grid-mesh distance stands in): the planner's check (anchors every 16 samples, the chord and
    motion bounds between them, branch and bound) against every pair measured at every sample.
    Its per-sample lower bounds never exceed the brute force's upper bound (the true distance);
    the closest distance it reports is never above the one at its own sample and no more than
    CLOSEST_TOL above the smallest over the motion, nor far below it; with a margin above that
    minimum check_samples finds the collision at the brute force's first sample under it (one
    motion goes deep into the hill), with one below it none."""
    from layla_planner.collision import SURFACE_TOL, _distances, _surface_bounds

    hf, box = _hill_mold(0.5, np.array([0.25, 0.0]), width=0.1)
    cm = cell_collision_model(CELL, box, ROBOT, surface=hf)
    S0 = len(cm.self_pairs) + len(cm.box_pairs)
    rng = np.random.default_rng(11)
    near = clear = 0
    for _ in range(4):
        q = _motion_through(_poses_over((0.25, 0.0, 0.3), rng, 4, tilt=0.5), 60)
        P0, P1 = _segments(cm, q)
        ds, db = _lower_bounds(cm, P0, P1)  # every pair, exact (no cutoff)
        lb_s, ub_s = _surface_bounds(cm, P0, P1)
        lo = np.concatenate((ds, db), axis=1)
        up = lo.copy()
        up[:, S0:] = ub_s
        assert np.all(lo[:, S0:] == lb_s) and np.all(up >= lo)
        V, measured, U, _ = _distances(cm, q, None, 0.1, 16, CLOSEST_TOL)
        assert np.all(V <= up + 1e-9)  # bounds everywhere, measured or not
        d, j, k = closest(cm, q)
        true_min = float(up.min())  # the smallest upper bound: at least the smallest true distance
        assert d <= up[k, j] + 1e-9 and d - CLOSEST_TOL <= true_min + 1e-9
        assert d >= float(lo.min()) - 2.0 * cm.surface.slack - SURFACE_TOL - 1e-9
        near += d < 0.1
        # the verdict at a margin 5 mm above the minimum: the first sample the brute force puts under it
        m_hi = max(true_min, 0.0) + 0.005
        rep = check_samples(dataclasses.replace(cm, margin=m_hi), q, stride=8)
        first_lo = int(np.flatnonzero((lo < m_hi).any(axis=1))[0])  # lower bound under: may collide
        first_up = int(np.flatnonzero((up < m_hi).any(axis=1))[0])  # upper bound under: does
        assert not rep.ok and first_lo <= rep.index <= first_up, (rep, first_lo, first_up)
        assert rep.distance < m_hi and rep.distance <= up[rep.index].min() + 1e-9
        if lo.min() > 0.002:
            assert check_samples(dataclasses.replace(cm, margin=float(lo.min()) - 0.002), q, stride=8).ok
            clear += 1
    assert near >= 2 and clear >= 2


class _Analytic:
    """Analytic height fields with exact derivatives (``evaluate`` as HeightField's): a sphere
    cap (convex, R 0.5 m) and a cylindrical trough (concave, R 0.6 m)."""

    def __init__(self, kind: str):
        self.kind, self.R = kind, 0.5 if kind == "sphere" else 0.6

    def centre(self, x, y):
        return (0.3, 0.2, -self.R) if self.kind == "sphere" else (x, 0.2, self.R)

    def evaluate(self, xy, order=0):
        x, y, R = xy[:, 0], xy[:, 1], self.R
        if self.kind == "sphere":
            w = np.sqrt(R * R - (x - 0.3) ** 2 - (y - 0.2) ** 2)
            out = (w - R, -(x - 0.3) / w, -(y - 0.2) / w, -1 / w - (x - 0.3) ** 2 / w**3,
                   -(x - 0.3) * (y - 0.2) / w**3, -1 / w - (y - 0.2) ** 2 / w**3)  # fmt: skip
        else:
            w = np.sqrt(R * R - (y - 0.2) ** 2)
            z0 = np.zeros_like(x)
            out = (R - w, z0, (y - 0.2) / w, z0, z0, 1 / w + (y - 0.2) ** 2 / w**3)
        return out[: (1, 3, 6)[order]]


@pytest.mark.parametrize("kind", ["sphere", "trough"])
def test_rough_surface_bounds_hold_on_analytic_molds(kind):
    """The cheap bounds a capsule's axis points get first (height maps by rings, the nearest
    node's surface point) hold round a sphere cap and a trough: above the mold the lower bound
    is never above the analytic distance and the upper one never below it; inside the mold the
    lower bound is negative and no higher than the height below the surface; beside the
    footprint never above the distance to the surface over its edge. The other bounds of the
    pipeline (the surface's own, coal's) hold at the same points."""
    from layla_planner.placement import MoldBox

    mold = _Analytic(kind)
    box = MoldBox(np.array([0.0, 0.0, -0.2]), np.array([0.6, 0.4, 0.0]), -0.2, CELL.laminate_matrix())
    sb = cell_collision_model(CELL, box, ROBOT, surface=mold).surface
    rng = np.random.default_rng(13)
    n = 4000
    p = np.column_stack((rng.uniform(-0.15, 0.75, n), rng.uniform(-0.15, 0.55, n), np.zeros(n)))
    c = np.clip(p[:, :2], sb.lo, sb.hi)
    f = mold.evaluate(c)[0]
    p[:, 2] = f + rng.uniform(-0.05, 0.4, n)
    inside_fp = np.all((p[:, :2] >= sb.lo) & (p[:, :2] <= sb.hi), axis=1)
    checks = {"rough": sb.rough_bounds(p), "own": sb.point_bounds(p), "coal": sb.mesh_bounds(p)}
    cx, cy, cz = mold.centre(p[:, 0], p[:, 1])
    v = p - np.column_stack(np.broadcast_arrays(cx, cy, cz))
    if kind == "sphere":
        dist = np.linalg.norm(v, axis=1) - mold.R
        foot = np.column_stack(np.broadcast_arrays(cx, cy, cz)) + mold.R * v / np.linalg.norm(v, axis=1)[:, None]
    else:
        rad = np.hypot(v[:, 1], v[:, 2])
        dist = mold.R - rad
        foot = p + (v / rad[:, None]) * (mold.R - rad)[:, None] * np.array([0.0, 1.0, 1.0])
    # above the mold, its closest point on the cap well inside the footprint: the analytic distance
    above = inside_fp & (dist > 0) & np.all((foot[:, :2] > sb.lo + 0.03) & (foot[:, :2] < sb.hi - 0.03), axis=1)
    above &= (foot[:, 2] > -0.25) & (foot[:, 2] < 0.05)
    below = inside_fp & (p[:, 2] < f)
    beside = ~inside_fp
    o = np.hypot(p[:, 0] - c[:, 0], p[:, 1] - c[:, 1])
    for name, (lb, ub) in checks.items():
        assert np.all(lb[above] <= dist[above] + 1e-9), name
        assert np.all(ub[above] >= dist[above] - 1e-9), name
        assert np.all(lb[below] <= p[below, 2] - f[below] + 1e-9) and np.all(lb[below] < 0), name
        assert np.all(lb[beside] <= np.hypot(o[beside], p[beside, 2] - f[beside]) + 1e-9), name
        assert np.all(lb[beside] >= -1e-9) or name != "rough", name  # beside the mold: outside it
    assert above.sum() > 500 and below.sum() > 100 and beside.sum() > 500
    lr = checks["rough"][0]
    assert np.median(dist[above] - lr[above]) < 0.05  # rough, but a bound that says something


@pytest.mark.parametrize("kind", ["sphere", "trough"])
def test_the_surface_distance_is_the_true_one_on_analytic_molds(kind):
    """A sphere cap and a cylindrical trough with their exact derivatives as the mold: every
    capsule's distance to the surface body equals the analytic one (the axis's distance to the
    sphere's centre less R, or R less its distance to the trough's axis, less the capsule's
    radius) to SURFACE_TOL (the trough, concave, to 0.5 mm) where it is below 0.2 m — lower bound
    never above it — wherever the
    closest point lies inside the footprint; ``closest`` of a motion over the mold gives the
    smallest of them."""
    from layla_planner.collision import SURFACE_TOL, _surface_bounds
    from layla_planner.placement import MoldBox

    mold = _Analytic(kind)
    tol = SURFACE_TOL if kind == "sphere" else 2.5 * SURFACE_TOL  # concave: the bend bounds it
    box = MoldBox(np.array([0.0, 0.0, -0.2]), np.array([0.6, 0.4, 0.0]), -0.2, CELL.laminate_matrix())
    cm = cell_collision_model(CELL, box, ROBOT, surface=mold)
    sb = cm.surface
    q = _poses_over((0.3, 0.2, 0.15), np.random.default_rng(7), 50, (-0.2, -0.15, -0.1), (0.2, 0.15, 0.1), tilt=0.4)
    P0, P1 = _segments(cm, q)
    lb, ub = _surface_bounds(cm, P0, P1)
    T = sb.T
    u = np.linspace(0.0, 1.0, 2001)[:, None]
    checked, exact = 0, np.full(lb.shape, np.inf)
    for n, c in enumerate(cm.surf_caps):
        r = cm.capsules[c].radius
        for i in range(len(q)):
            a, b = (P0[i, c] - T[:3, 3]) @ T[:3, :3], (P1[i, c] - T[:3, 3]) @ T[:3, :3]
            pts = a + u * (b - a)
            cx, cy, cz = mold.centre(pts[:, 0], pts[:, 1])
            v = pts - np.column_stack(np.broadcast_arrays(cx, cy, cz))
            if kind == "sphere":
                dist = np.linalg.norm(v, axis=1) - mold.R
                foot = (
                    np.column_stack(np.broadcast_arrays(cx, cy, cz)) + mold.R * v / np.linalg.norm(v, axis=1)[:, None]
                )
            else:
                rad = np.hypot(v[:, 1], v[:, 2])
                dist = mold.R - rad
                foot = pts + (v / rad[:, None]) * (mold.R - rad)[:, None] * np.array([0.0, 1.0, 1.0])
            k = int(np.argmin(dist))
            if dist[k] <= 0.0 or not np.all((foot[k, :2] > sb.lo + 0.03) & (foot[k, :2] < sb.hi - 0.03)):
                continue  # inside, or the closest point off the footprint (its edge then counts)
            if foot[k, 2] < -0.25 or foot[k, 2] > 0.05:
                continue  # the sphere's lower half, the trough's upper: not the mold
            exact[i, n] = true = float(dist[k]) - r
            assert lb[i, n] <= true + 1e-9 and ub[i, n] >= true - 1e-9
            if true < 0.2:
                assert lb[i, n] == pytest.approx(true, abs=tol), (cm.capsules[c].name, i, lb[i, n], ub[i, n], true)
                checked += 1
    assert checked >= 12
    # the smallest over the poses as a "motion" (every pair exact to CLOSEST_TOL)
    d, j, k = closest(cm, q)
    assert d - CLOSEST_TOL - tol <= exact.min() + 1e-9


def test_minimum_distance_per_course_and_transfer_in_the_plan_and_the_check():
    """The plan's JSON gives each course's and each transfer's closest pair and distance, equal
    to an independent check of the samples; ``layla check`` gives each course's over its joint
    path, and names a collision with an obstacle there."""
    from layla_planner.check import check_laminate
    from layla_planner.sequencing import plan_laminate

    idx = index_laminate(DEMO)
    lp = plan_laminate(idx, CELL, layers=[1])
    doc = lp.to_json()
    cm = cell_collision_model(CELL, lp.box, ROBOT)
    for step, js in zip(lp.sequence.steps, doc["sequence"]["steps"]):
        tr, info = step.course.trajectory, step.course.trajectory.info
        contact = contact_mask(tr.phase_array(), tr.s_array(), CELL.process.extension_length)
        assert check_samples(cm, tr.q_array(), contact).ok
        # the closest pair over every sample, by brute force: every pair exactly at every sample
        ds, db = _lower_bounds(cm, *_segments(cm, tr.q_array()))
        db = np.where(cm.contact_pairs[None, :] & contact[:, None], np.inf, db)
        full = np.concatenate((ds, db), axis=1)
        k, p = np.unravel_index(int(np.argmin(full)), full.shape)
        assert full[k, p] - 1e-12 <= info.min_distance <= full[k, p] + CLOSEST_TOL
        if full[k, p] < np.partition(full.min(axis=1), 1)[1] - CLOSEST_TOL:  # a clear closest sample
            assert info.closest_pair == list(cm.pair_of(p)) and info.closest_s == tr.s_array()[k]
        t = js["transfer"]
        d, j = sample_distances(cm, step.transfer.q)
        assert d.min() - 1e-12 <= t["min_distance"] <= d.min() + CLOSEST_TOL
        assert t["min_distance"] >= CELL.safety.min_clearance
        assert t["closest_pair"] == list(cm.pair_of(int(j[np.argmin(d)])))
    # the check: a crate over the first course's middle (as laid), 40 mm above the laminate
    chk = check_laminate(idx, CELL)
    c0 = chk.courses[0]
    assert c0.min_distance is not None and 0.02 < c0.min_distance < 0.2 and c0.closest.startswith("head–table")
    assert c0.to_dict()["min_distance"] == c0.min_distance
    mid = np.median(index_laminate(DEMO).read(idx.entries[0]).points, axis=0)
    crate = Obstacle("crate", [mid[0] - 0.1, mid[1] - 0.1, 0.04, mid[0] + 0.1, mid[1] + 0.1, 0.3], "laminate")
    hit = check_laminate(idx, _with(CELL, obstacle=[crate])).courses[0]
    assert hit.min_distance is not None and hit.min_distance < 0
    assert "head collides with obstacle 'crate' at arc length" in hit.closest and "penetration" in hit.closest


def test_an_abort_stop_is_checked_and_one_into_an_obstacle_is_named():
    """prepare.stop_clearance (the daemon's worker, after the stop is spliced): a joint stop
    from the middle of the home → course transfer is clear; with a crate where the head goes
    while stopping it names the pair and says the stop was streamed; a stop clear of everything
    but closer than ``safety.min_clearance`` is reported as such."""
    from layla_daemon import prepare
    from layla_planner.transfer import plan_stop, tick_state

    traj, q, k, _, _ = _crate_on_transfer()
    lim = transfer_limits(ROBOT, CELL.transfer)
    spec = prepare.robot_spec(ROBOT)
    box = _demo_box()
    q0, v0, a0 = tick_state(q[k - 3 : k + 1])
    stop = plan_stop(q0, v0, a0, lim)
    assert len(stop) > 10 and np.abs(stop[-1] - q[k]).max() > 1e-3  # it moves on while braking
    assert prepare.stop_clearance(spec, CELL, box, stop, 0.004) == ""
    tip = fk_tcp(ROBOT, stop[-1], CELL.tcp_matrix())
    at_rest = tip[:3, 3] - 0.3 * tip[:3, 2]  # the head's axis where the robot comes to rest
    crate = [float(x) for x in (*(at_rest - 0.05), *(at_rest + 0.05))]
    cell = _with(CELL, obstacle=[Obstacle("crate", crate)])
    note = prepare.stop_clearance(spec, cell, box, stop, 0.004)
    assert note.startswith("the abort stop collides: head penetrates obstacle 'crate' by ") and "streamed" in note

    # clear of every body, but closer than a (larger) minimum clearance: said so, with the pair
    cm = cell_collision_model(CELL, box, ROBOT)
    d, jp = sample_distances(cm, stop, cutoff=1.0)
    a, b = cm.pair_of(int(jp[np.argmin(d)]))
    strict = _with(CELL, safety=msgspec.structs.replace(CELL.safety, min_clearance=float(d.min()) + 0.01))
    note = prepare.stop_clearance(spec, strict, box, stop, 0.004)
    said = float(note.removeprefix("the abort stop comes within ").split(" mm")[0]) * 1e-3
    assert d.min() - 1e-4 <= said <= d.min() + CLOSEST_TOL + 1e-4  # closest: within CLOSEST_TOL
    assert f"mm of {b} ({a}, " in note and note.endswith(
        f"below the {strict.safety.min_clearance * 1e3:g} mm clearance (safety.min_clearance)"
    )
    # closer than a (larger) collision margin, but apart: a collision that comes within, no penetration
    wide = _with(CELL, collision=msgspec.structs.replace(CELL.collision, margin=float(d.min()) + 0.005))
    note = prepare.stop_clearance(spec, wide, box, stop, 0.004)
    assert note.startswith(f"the abort stop collides: {a} comes within ") and f"mm of {b} at " in note, note
    assert f"below the {wide.collision.margin * 1e3:g} mm collision margin" in note and "penetrat" not in note
    said = float(note.split(" comes within ")[1].split(" mm")[0]) * 1e-3
    assert d.min() - 1e-4 <= said <= d.min() + CLOSEST_TOL + 1e-4


def test_an_abort_stop_along_the_deposit_is_checked_as_the_course_is():
    """A stop along a course's path on the flat demo mold: a course's head is not checked against
    the mold box and the table where the roller is on the mold (it rides ``head_clearance`` above
    the laminate by design), and neither is the stop where its TCP lies on the mold
    (``prepare.stop_contact``): with the head housing 8 mm above the TCP — under the 20 mm
    ``safety.min_clearance`` — the course is planned and a stop from the middle of its deposit is
    clear, while checked without the contact the head would be 8 mm from the mold. A stop
    from the approach, above the mold, has no sample on it."""
    from layla_daemon import prepare
    from layla_planner.trajectory import DEPOSIT
    from layla_planner.transfer import path_stop_bounds, plan_path_stop

    cell = _with(CELL, collision=msgspec.structs.replace(CELL.collision, head_clearance=0.008))
    idx = index_laminate(DEMO)
    box = _demo_box()
    tr = plan_course(course_as_laid(idx, 1, 6, cell), cell, ROBOT).trajectory
    q, s, ph = tr.q_array(), tr.s_array(), tr.phase_array()
    bounds = path_stop_bounds(q, s, ROBOT, tr.dt)
    dep = np.flatnonzero(ph == DEPOSIT)
    stop, _ = plan_path_stop(q, s, int(dep[len(dep) // 2]), tr.dt, *bounds)
    assert len(stop) > 10
    cm = cell_collision_model(cell, box, ROBOT)
    on = prepare.stop_contact(cm, cell, box, stop)
    assert on.all()  # every sample of the stop is on the deposit's path, on the mold
    d, j, _ = closest(cm, stop, cutoff=0.1)  # as the stop was checked before: no contact
    assert d < cell.safety.min_clearance and cm.pair_of(j)[0] == "head" and cm.pair_of(j)[1] in ("mold", "table")
    assert prepare.stop_clearance(prepare.robot_spec(ROBOT), cell, box, stop, tr.dt) == ""
    # the course's own contact samples are where the stop's TCP test says: the whole course
    contact = contact_mask(ph, s, cell.process.extension_length)
    assert np.array_equal(prepare.stop_contact(cm, cell, box, q)[contact], np.ones(contact.sum(), bool))
    early = int(np.flatnonzero(~contact & (s < 0))[len(np.flatnonzero(~contact & (s < 0))) // 2])
    far, _ = plan_path_stop(q, s, early, tr.dt, *bounds)
    assert not prepare.stop_contact(cm, cell, box, far).any()


def test_closest_points_of_a_pair_are_on_its_bodies_and_as_far_apart_as_the_screen_says():
    """``closest_points`` (what the viewer draws): for every pair at random poses the two points
    are as far apart as the pair's signed distance from the NumPy screen, the first lies on the
    capsule's surface (radius from its segment, whose ends are the FK frame's points), the
    second on the other body's."""
    from layla_planner.collision import capsule_segments, closest_points

    rng = np.random.default_rng(7)
    q = rng.uniform(ROBOT.lower, ROBOT.upper, size=(6, 6))
    cell = _with(CELL, obstacle=[Obstacle("post", [1.0, -1.2, 0.0, 1.3, -0.9, 1.6])])
    cm = cell_collision_model(cell, _demo_box(), ROBOT)
    F = joint_frames(ROBOT, q)
    P0, P1 = capsule_segments(cm, q)
    n = 0
    for k in range(len(q)):
        p0, p1 = capsule_segments(cm, q[k])
        assert np.array_equal(p0, P0[k]) and np.array_equal(p1, P1[k])
        for c, cap in enumerate(cm.capsules):  # the segment rides on its joint's FK frame
            if cap.joint:
                T = F[k, cap.joint - 1]
                assert np.allclose(p1[c], T[:3, :3] @ cap.p1 + T[:3, 3], atol=1e-12)
        ds, db = _lower_bounds(cm, P0[k : k + 1], P1[k : k + 1])
        d_all = np.concatenate((ds[0], db[0]))
        for j in range(len(d_all)):
            pair = cm.pair_of(j)
            a, b, d = closest_points(cm, q[k], pair)
            if d_all[j] < 0:  # penetrating: coal's depth is the translation that separates them
                assert d < 0, pair
                continue
            assert d == pytest.approx(d_all[j], abs=2e-5), pair
            if d > 1e-4:
                assert np.linalg.norm(a - b) == pytest.approx(d, abs=2e-5), pair
                ca = cm.capsules[[x.name for x in cm.capsules].index(pair[0])]
                i = cm.capsules.index(ca)
                u = np.clip(np.dot(a - p0[i], p1[i] - p0[i]) / np.dot(p1[i] - p0[i], p1[i] - p0[i]), 0.0, 1.0)
                on_axis = np.linalg.norm(a - p0[i] - u * (p1[i] - p0[i]))
                assert on_axis == pytest.approx(ca.radius, abs=2e-5)
                n += 1
    assert n > 50
    with pytest.raises(KeyError):
        closest_points(cm, q[0], ("head", "no such body"))


def test_the_head_over_a_curved_mold_keeps_the_distance_it_really_has():
    """demoCurved (reconstructed mold): the head housing ends 50 mm above the TCP, along the
    roller's normal, so over the mold's convex surface it is 50 mm from it (coal's distance of the
    head capsule to the surface's grid mesh at every sample); the planner's measure of that pair
    is a lower bound at every sample and the true one where it is closest (the old slope bound
    said 13.6 mm)."""
    from layla_planner.collision import REPORT_RANGE, _distances, closest_points

    cm, tr = _planned_on_its_mold("demoCurved", 1, 1)
    info = tr.info
    # the course's closest pair overall may be the arm's own (the link arm's edge and the
    # forearm, 49.5 mm at the approach's start): the head's distance to the surface is its pair's,
    # coal's to the surface's grid mesh at every sample, and the planner's there
    q = tr.q_array()
    coal_d = np.array([closest_points(cm, qk, ("head", "mold surface"))[2] for qk in q])
    k = int(np.argmin(coal_d))
    d = float(coal_d[k])
    assert 0.0490 <= d <= 0.0501 + cm.surface.slack and info.min_distance <= d + 1e-6
    V = _distances(cm, q, None, REPORT_RANGE, 8, None)[0]
    j = [cm.pair_of(i) for i in range(V.shape[1])].index(("head", "mold surface"))
    assert np.all(V[:, j] <= coal_d + cm.surface.slack + 1e-6)  # lower bounds everywhere
    assert V[k, j] <= d + 1e-6 and d - cm.surface.slack - V[k, j] < 1e-3  # and true where it is closest


def test_mesh_obstacle_is_checked_as_its_oriented_box(tmp_path):
    """``[[obstacle]] mesh = "…"``: a crate given as an STL (turned 30° about z, in the base frame)
    on a transfer's path is found with its pair at the first 4 ms sample the box form finds, and
    the transfer goes round it; every vertex of the mesh is inside the box it is checked as."""
    import trimesh

    traj, q, k, mid_head, _ = _crate_on_transfer()
    box = _demo_box()
    crate = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    Rz = trimesh.transformations.rotation_matrix(np.radians(30.0), (0, 0, 1))
    crate.apply_transform(Rz)
    crate.apply_translation(mid_head)
    crate.export(tmp_path / "crate.stl")
    f = tmp_path / "cell.toml"
    f.write_text('[[obstacle]]\nname = "crate"\nmesh = "crate.stl"\n')
    cell = _with(CELL, obstacle=load_cell(f).obstacle)
    assert cell.obstacle[0].mesh == str(tmp_path / "crate.stl")  # resolved next to the cell file
    cm = cell_collision_model(cell, box, ROBOT)
    ob = next(b for b in cm.boxes if b.name == "obstacle 'crate'")
    local = (np.asarray(trimesh.load(tmp_path / "crate.stl").vertices, float) - ob.c) @ ob.R
    assert (np.abs(local) <= ob.h).all()
    assert ob.h == pytest.approx(np.full(3, 0.05), abs=2e-6)  # the crate's own box, not an axis-aligned one
    rep = check_samples(cm, q)
    assert not rep.ok and rep.pair == ("head", "obstacle 'crate'") and 0 < rep.index <= k
    assert check_samples(cm, q[: rep.index]).ok
    t = plan_clear_transfer(
        CELL.home(),
        traj.q_array()[0],
        transfer_limits(ROBOT, CELL.transfer),
        0.004,
        robot=ROBOT,
        tcp=CELL.tcp_matrix(),
        box=box,
        collision=cm,
        min_clearance=cell.safety.min_clearance,
    )
    assert t.kind == "raised"
    _assert_clear_every_sample(cm, t.q, cell.safety.min_clearance)
    # a bad obstacle entry is named at load
    for text, match in (
        ('mesh = "nope.stl"\n', r"obstacle 1 \('crate'\): `mesh` = 'nope.stl': no such file"),
        ('mesh = "crate.stl"\nbox = [0, 0, 0, 1, 1, 1]\n', r"give either `box` or `mesh`, not both"),
        ("", r"give either `box` or `mesh`, not neither"),
        ("box = [100, 100, 200, 300, 300, 500]\n", r"reaches 500 m .* millimetres"),
    ):
        f.write_text('[[obstacle]]\nname = "crate"\n' + text)
        with pytest.raises(ConfigError, match=match):
            load_cell(f)
    (tmp_path / "empty.stl").write_text("solid x\nendsolid x\n")
    f.write_text('[[obstacle]]\nname = "crate"\nmesh = "empty.stl"\n')
    with pytest.raises(Exception, match=r"empty.stl: (no triangles|cannot read) .*obstacle mesh"):
        cell_collision_model(load_cell(f), box, ROBOT)


def _planned_on_its_mold(name: str, layer: int, course: int):
    """A shipped laminate's reconstructed mold as the collision body and one of its courses
    planned on it: (the model, the trajectory)."""
    from layla_planner.surface import laminate_mold, mold_body

    idx = index_laminate(DATA / f"{name}.txt")
    box = MoldBox.from_index(idx, CELL, Placement())
    mold = laminate_mold(idx, CELL)
    cm = cell_collision_model(CELL, box, ROBOT, surface=mold_body(mold))
    c = course_as_laid(idx, layer, course, CELL, stacking=resolve_stacking(idx, CELL))
    return cm, plan_course(c, CELL, ROBOT, collision=cm, mold=mold).trajectory


@pytest.fixture(scope="module")
def complex_course():
    """complexPath's reconstructed mold as the collision body and its course L1 C2 as planned:
    (the model, q (K, 6), the contact mask (K,))."""
    cm, tr = _planned_on_its_mold("complexPath", 1, 2)
    return cm, tr.q_array(), contact_mask(tr.phase_array(), tr.s_array(), CELL.process.extension_length)


def test_the_planners_check_over_complex_paths_reconstructed_mold_is_true_to_coal(complex_course):
    """complexPath (its reconstructed mold bends with radii of 50–200 mm under the head: the
    surface's own bounds are loose there, coal's distance to the grid mesh stands in at the
    anchors' closest axis points): on a planned course, the planner's check (anchors every 16
    samples, rough bounds first, coal only where they matter, the bounds between) gives at every
    4th sample a head–surface bound no higher than coal's capsule distance to the grid mesh (+
    its slack), the closest pair it reports is within CLOSEST_TOL (+ the mesh's slack both
    ways) of the smallest of coal's, and a margin just above that minimum is found at or before
    coal's first sample under it."""
    from layla_planner.collision import REPORT_RANGE, _distances, closest_points

    cm, q, contact = complex_course
    ks = np.arange(0, len(q), 4)
    coal_d = np.array([closest_points(cm, q[k], ("head", "mold surface"))[2] for k in ks])
    slack = cm.surface.slack
    V = _distances(cm, q, contact, REPORT_RANGE, 16, CLOSEST_TOL)[0]
    j = [cm.pair_of(i) for i in range(V.shape[1])].index(("head", "mold surface"))
    assert np.all(V[ks, j] <= coal_d + slack + 1e-6)  # lower bounds at every sample looked at
    rep = check_samples(cm, q, contact)
    assert rep.ok and rep.pair == ("head", "mold surface")
    assert float(coal_d.min()) - slack - CLOSEST_TOL - 1e-6 <= rep.distance <= float(coal_d.min()) + slack + 1e-6
    margin = float(coal_d.min()) + 0.002  # coal's own first sample under it (of those looked at)
    hit = check_samples(dataclasses.replace(cm, margin=margin), q, contact, closest=False)
    assert not hit.ok and hit.pair == ("head", "mold surface")
    first = int(ks[np.flatnonzero(coal_d + slack < margin)[0]])  # surely under the margin there
    assert hit.index <= first and hit.distance < margin


def test_the_mesh_upper_bound_of_a_capsule_holds_coals_capsule_distance(complex_course):
    """Where coal gave axis points of a capsule their distance to the surface's grid mesh
    (complexPath's head over troughs it is beyond the focal distance of), the smallest of them
    less the radius (``mesh_up``) is at least coal's distance from the whole capsule to that
    mesh: the planner's check does not ask coal for the capsule where that less the slack is at
    most its lower bound (coal's could not raise it). And the surface's lower bound is no more
    than that plus the slack (the surface is within it of the mesh)."""
    from layla_planner.collision import SURFACE, _surface_bounds, closest_points

    cm, q, _ = complex_course
    ks = np.arange(0, len(q), 8)
    P0, P1 = _segments(cm, q[ks])
    lb, _, _, mu = _surface_bounds(cm, P0, P1, cutoff=0.1, points=True)
    rows, cols = np.nonzero(np.isfinite(mu))
    assert len(rows) >= 40
    slack = cm.surface.slack
    names = [cm.capsules[c].name for c in cm.surf_caps]
    for i, n in zip(rows, cols):
        d = closest_points(cm, q[ks[i]], (names[n], SURFACE))[2]  # coal: the capsule to the grid mesh
        assert d <= mu[i, n] + 1e-9, (names[n], ks[i], d, mu[i, n])
        assert lb[i, n] <= mu[i, n] + slack + 1e-9
