"""Courses on the analytic molds of tests/analytic_molds.py, measured by forward kinematics
against the TRUE surface: roller tilt, the lifts' true clearance, deposit ends, laydown speed.

    .venv/bin/python benchmarks/unseen_molds.py [--molds wavy,bowl] [--angles 0,35,90] [--kinds recon,six,mesh,sixmesh]

Per mold, angle and kind (``recon``: terraced three-column file, the mold reconstructed from
its waypoints; ``six``: six-column file, exact normals; ``mesh``: terraced three-column with the
mold's STL; ``sixmesh``: six-column with the STL) the outer and middle courses of layer 1 are planned; printed per course: the largest
tilt on the deposit (° and where: arc length from the nearer end), the lifts' lowest height
above the true surface and at their ends (mm), what the plan says (lift clearance, lift beyond
the data), the deposit ends' distance from the first/last waypoint (mm), the laydown speed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from analytic_molds import CELL, ROBOT, Mold, courses_xy, measure, write_laminate, write_stl  # noqa: E402
from layla_planner.laminate import index_laminate  # noqa: E402
from layla_planner.pathsearch import PlanningError  # noqa: E402
from layla_planner.planner import plan_course  # noqa: E402
from layla_planner.surface import laminate_mold  # noqa: E402
from layla_planner.trajectory import APPROACH, RETRACT  # noqa: E402

NAMES = ("cone", "ellipsoid", "tilted", "wavy", "bowl", "oblique", "ridge")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--molds", default=",".join(NAMES))
    p.add_argument("--angles", default="0,35,90")
    p.add_argument("--kinds", default="recon,six,mesh")
    p.add_argument("--courses", default="1,5,9", help="course numbers of layer 1 (1-based)")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="unseen_molds_"))
    print(
        f"{'mold':9s} {'ang':>3s} {'kind':5s} {'c':>2s} {'tilt°':>6s} {'at mm':>6s} {'lift min':>8s} "
        f"{'lift end':>8s} {'said':>5s} {'beyond':>6s} {'ends mm':>11s} {'v m/s':>6s} {'note'}"
    )
    worst: dict[str, float] = {}
    t_all = time.process_time()
    for name in args.molds.split(","):
        mold = Mold(name)
        stl = write_stl(tmp / f"{name}.stl", mold) if "mesh" in args.kinds else None
        for angle in map(float, args.angles.split(",")):
            xys = courses_xy(angle)
            for kind in args.kinds.split(","):
                six = kind in ("six", "sixmesh")
                f = write_laminate(tmp / f"{name}_{angle:g}_{kind}.txt", mold, xys, normals=six, terraces=not six)
                idx = index_laminate(f)
                m = laminate_mold(idx, CELL, mesh=stl if kind in ("mesh", "sixmesh") else None)
                for c in map(int, args.courses.split(",")):
                    try:
                        res = plan_course(idx.read(1, c), CELL, ROBOT, mold=m)
                    except PlanningError as e:
                        print(f"{name:9s} {angle:3.0f} {kind:5s} {c:2d} failed: {e}")
                        continue
                    r = measure(res, mold, xys[c - 1])
                    s = res.tick_s[r["dep"]]
                    i = int(np.argmax(r["tilt"]))
                    at = min(s[i], res.path.length - s[i])
                    lifts = (r["phase"] == APPROACH) | (r["phase"] == RETRACT)
                    h = r["height"]
                    info = res.trajectory.info
                    key = f"{kind}"
                    worst[key + " tilt"] = max(worst.get(key + " tilt", 0.0), float(r["tilt"].max()))
                    worst[key + " lift end"] = min(worst.get(key + " lift end", 1.0), float(min(h[0], h[-1])))
                    worst[key + " lift min"] = min(worst.get(key + " lift min", 1.0), float(h[lifts].min()))
                    ends = max(r["start"], r["end"])
                    worst[key + " ends"] = max(worst.get(key + " ends", 0.0), float(ends))
                    note = "; ".join(w[:60] for w in info.warnings if "tilt" in w or "lift" in w)
                    print(
                        f"{name:9s} {angle:3.0f} {kind:5s} {c:2d} {r['tilt'].max():6.2f} {at * 1e3:6.0f} "
                        f"{h[lifts].min() * 1e3:8.1f} {min(h[0], h[-1]) * 1e3:8.1f} {info.lift_clearance * 1e3:5.1f} "
                        f"{info.lift_beyond_data * 1e3:6.0f} {r['start'] * 1e3:5.2f}/{r['end'] * 1e3:5.2f} "
                        f"{info.laydown_speed:6.3f} {note}",
                        flush=True,
                    )
    print("worst:", ", ".join(f"{k} {v * (1 if 'tilt' in k else 1e3):.2f}" for k, v in sorted(worst.items())))
    print(f"CPU {time.process_time() - t_all:.1f} s, load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
