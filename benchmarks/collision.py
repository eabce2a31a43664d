"""Time to check one course at every 4 ms sample against the cell's collision model (#16).

    .venv/bin/python benchmarks/collision.py [--laminate demo] [--repeat 20]

Plans every course of the laminate (reference cell, its mold box; a curved mold's surface as
its body, as ``plan_laminate`` builds it), then times on each course's samples (approach,
deposit, retract), median and worst over the repeats (wall time, and the process's CPU time,
which other processes on a loaded machine inflate less):

* the check alone, :func:`~layla_planner.collision.check_samples` with ``closest=False`` (what
  the daemon runs before streaming);
* the planner's whole check: the same with the closest pair over every sample (``closest=True``,
  what ``plan_course`` runs), against the 5 ms target;
* :func:`~layla_planner.collision.sample_distances` (every sample's smallest distance, exact
  within 0.1 m; transfers' ends and per-tick reports use it).

Also the model build time (a curved mold's grid mesh for coal, built on first use, apart) and,
for scale, the check done naively (pinocchio's computeDistances sample by sample, boxes only) on
one course. Several laminates may be given; the load average is printed with each summary (CPU
time on a loaded host is inflated too: compare figures taken at similar loads).

    .venv/bin/python benchmarks/collision.py --laminate demoCurved complexPath ExampleRik2 --repeat 10

Instructions instead of time (load does not inflate them): ``--callgrind`` plans the courses,
checks each once (the caches warm), then runs only the planner's check of every course
``--repeat`` times inside one ``functools.reduce`` call and prints how many checks it ran;
under callgrind, collecting only within that call:

    valgrind --tool=callgrind --callgrind-out-file=/dev/null --collect-atstart=no \
        --toggle-collect=functools_reduce .venv/bin/python benchmarks/collision.py \
        --laminate complexPath --repeat 1 --callgrind

gives the instructions of those checks ("Collected"); divided by the checks, the mean per
course (figures in docs/design.md, #16).
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from layla_planner.cell import default_cell  # noqa: E402
from layla_planner.collision import cell_collision_model, check_samples, contact_mask, sample_distances  # noqa: E402
from layla_planner.laminate import index_laminate  # noqa: E402
from layla_planner.placement import MoldBox, Placement, course_as_laid, resolve_stacking  # noqa: E402
from layla_planner.pathsearch import PlanningError  # noqa: E402
from layla_planner.planner import COLLISION_STRIDE, plan_course  # noqa: E402
from layla_planner.surface import laminate_mold, mold_body  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "layla_planner", "data", "laminates")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--laminate", nargs="+", default=["demo"], help="shipped laminate names (default demo)")
    ap.add_argument("--repeat", type=int, default=20, help="timed checks per course (default 20)")
    ap.add_argument("--max-courses", type=int, default=12, help="courses planned and timed (default 12)")
    ap.add_argument(
        "--callgrind", action="store_true", help="only the planner's checks, inside functools.reduce (see above)"
    )
    args = ap.parse_args()
    if args.callgrind:
        jobs = [job for name in args.laminate for job in planned(name, args.max_courses)]
        for cm, q, contact in jobs:  # caches (the grid mesh, height maps) built outside the count
            check_samples(cm, q, contact, stride=COLLISION_STRIDE)
        n = functools.reduce(
            lambda k, job: k + bool(check_samples(*job, stride=COLLISION_STRIDE)), jobs * args.repeat, 0
        )
        print(f"{n} planner's checks of {len(jobs)} courses")
        return 0
    for name in args.laminate:
        bench(name, args.repeat, args.max_courses)
    return 0


def planned(name: str, max_courses: int) -> list:
    """(collision model, q (K, 6), contact (K,)) of the first ``max_courses`` courses of a shipped
    laminate that plan (as :func:`bench` plans them)."""
    cell = default_cell()
    robot = cell.robot_model()
    idx = index_laminate(os.path.join(DATA, f"{name}.txt"))
    mold = laminate_mold(idx, cell, mesh=cell.mold.mesh)
    cm = cell_collision_model(cell, MoldBox.from_index(idx, cell, Placement()), robot, surface=mold_body(mold))
    stacking, out = resolve_stacking(idx, cell), []
    for e in idx.entries[:max_courses]:
        try:
            traj = plan_course(
                course_as_laid(idx, e.layer, e.course, cell, stacking=stacking), cell, robot, collision=cm, mold=mold
            ).trajectory
        except PlanningError:
            continue
        out.append(
            (cm, traj.q_array(), contact_mask(traj.phase_array(), traj.s_array(), cell.process.extension_length))
        )
    return out


def bench(name: str, repeat: int, max_courses: int) -> None:
    """Plan and time the courses of one laminate (see the module docstring)."""
    cell = default_cell()
    robot = cell.robot_model()
    idx = index_laminate(os.path.join(DATA, f"{name}.txt"))
    box = MoldBox.from_index(idx, cell, Placement())
    mold = laminate_mold(idx, cell, mesh=cell.mold.mesh)
    t0 = time.perf_counter()
    cm = cell_collision_model(cell, box, robot, surface=mold_body(mold))
    built = time.perf_counter() - t0
    mesh = ""
    if cm.surface is not None:
        t0 = time.perf_counter()
        cm.surface.mesh()
        mesh = f" (+ {(time.perf_counter() - t0) * 1e3:.1f} ms for the surface's grid mesh, once)"
    print(
        f"{name}: collision model: {len(cm.capsules)} moving bodies, {len(cm.boxes)} fixed, "
        f"{len(cm.self_pairs)} self pairs + {len(cm.box_pairs)} body–box pairs"
        f"{f' + {len(cm.surf_caps)} body–mold surface' if cm.surface is not None else ''}; built in "
        f"{built * 1e3:.1f} ms{mesh}"
    )
    stacking = resolve_stacking(idx, cell)
    worst_all, cpu_all, check_all, sd_all, cpu_min = [], [], [], [], []
    for e in idx.entries[:max_courses]:
        try:
            traj = plan_course(
                course_as_laid(idx, e.layer, e.course, cell, stacking=stacking), cell, robot, collision=cm, mold=mold
            ).trajectory
        except PlanningError as err:  # (an export defect, a collision): not timed, said why
            print(f"L{e.layer} C{e.course}: not planned ({err.reason})")
            continue
        q = traj.q_array()
        contact = contact_mask(traj.phase_array(), traj.s_array(), cell.process.extension_length)
        times, cpu, cpu_check, cpu_sd = [], [], [], []
        for _ in range(repeat):
            c0 = time.process_time()
            check_samples(cm, q, contact, closest=False)  # as the daemon runs it (its stride)
            cpu_check.append(time.process_time() - c0)
            t1, c1 = time.perf_counter(), time.process_time()
            rep = check_samples(cm, q, contact, stride=COLLISION_STRIDE)
            times.append(time.perf_counter() - t1)
            cpu.append(time.process_time() - c1)
            c2 = time.process_time()
            sample_distances(cm, q, contact)
            cpu_sd.append(time.process_time() - c2)
        med, worst = statistics.median(times), max(times)
        worst_all.append(med)
        cpu_all.append(statistics.median(cpu))
        cpu_min.append(min(cpu))
        check_all.append(statistics.median(cpu_check))
        sd_all.append(statistics.median(cpu_sd))
        print(
            f"L{e.layer} C{e.course}: {len(q)} samples ({len(q) * traj.dt:.1f} s): check + closest median "
            f"{med * 1e3:.2f} ms (CPU {cpu_all[-1] * 1e3:.2f} ms, fastest {cpu_min[-1] * 1e3:.2f}; check alone {check_all[-1] * 1e3:.2f}, "
            f"sample_distances {sd_all[-1] * 1e3:.2f}), worst {worst * 1e3:.2f} ms; "
            f"{rep.describe(traj.t_array(), traj.s_array())}; "
            f"{rep.checked_exact} coal queries"
        )
    if not cpu_all:
        print(f"{name}: no course planned")
        return
    print(
        f"{name}: median over courses of the per-course median: {statistics.median(worst_all) * 1e3:.2f} ms; "
        f"slowest course {max(worst_all) * 1e3:.2f} ms; CPU time of check + closest (the planner's) median "
        f"{statistics.median(cpu_all) * 1e3:.2f} ms, slowest {max(cpu_all) * 1e3:.2f} ms (target ≤ 5 ms; the fastest "
        f"repeat's median {statistics.median(cpu_min) * 1e3:.2f} ms); "
        f"check alone median {statistics.median(check_all) * 1e3:.2f} ms, slowest {max(check_all) * 1e3:.2f} ms; "
        f"sample_distances median {statistics.median(sd_all) * 1e3:.2f} ms; load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    # for scale: pinocchio + coal sample by sample on the last course
    import pinocchio as pin

    data, gd = robot.pin_model.createData(), pin.GeometryData(cm.geometry)
    t1 = time.perf_counter()
    for k in range(len(q)):
        pin.updateGeometryPlacements(robot.pin_model, data, cm.geometry, gd, q[k])
        pin.computeDistances(cm.geometry, gd)
    print(f"naive per-sample pinocchio computeDistances of that course: {(time.perf_counter() - t1) * 1e3:.1f} ms")


if __name__ == "__main__":
    sys.exit(main())
