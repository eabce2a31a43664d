"""Roller tilt and laydown speed of planned laminates, measured by FK against the mold surface.

    .venv/bin/python benchmarks/molds.py DIR [DIR ...]

DIR is the output of ``layla plan FILE -o DIR`` (CSVs + summary.json). For every planned course
the deposit ticks are run through forward kinematics and the tool z axis is compared with the
normal of the laminate's mold (reconstructed from all waypoints of the file, or ``--mold``) at
the TCP. Prints per laminate: planned / failed, median and max roller tilt (°), median laydown
speed (m/s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from layla_planner.cell import default_cell  # noqa: E402
from layla_planner.kinematics import fk  # noqa: E402
from layla_planner.laminate import index_laminate  # noqa: E402
from layla_planner.surface import laminate_mold  # noqa: E402
from layla_planner.trajectory import read_csv  # noqa: E402
from layla_planner.transforms import inverse  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dirs", nargs="+")
    p.add_argument("--mold", help="mold mesh (default: reconstructed from the waypoints)")
    args = p.parse_args(argv)
    cell = default_cell()
    robot = cell.robot_model()
    inv_lam = inverse(cell.laminate_matrix())
    print(f"{'laminate':28s} {'planned':>8s} {'failed':>7s} {'tilt med°':>10s} {'tilt max°':>10s} {'v med m/s':>10s}")
    for d in map(Path, args.dirs):
        summary = json.loads((d / "summary.json").read_text())
        courses = summary["courses"]
        ok = [c for c in courses if c["status"] == "ok"]
        index = index_laminate(summary["laminate"])
        stacking = (summary.get("placement") or {}).get("stacking", "none")
        mold = laminate_mold(index, cell, stacking, mesh=args.mold)
        tilts = []
        for c in ok:
            data = read_csv(d / c["file"])
            dep = np.asarray(data["phase"]) == "deposit"
            T = inv_lam @ fk(robot, data["q"][dep]) @ cell.tcp_matrix()
            _, n = mold.surface_of(c["layer"]).project(T[:, :3, 3])
            tilts.append(np.degrees(np.arccos(np.clip(np.sum(-T[:, :3, 2] * n, axis=1), -1, 1))))
        t = np.concatenate(tilts) if tilts else np.zeros(1)
        v = np.median([c["laydown_speed"] for c in ok]) if ok else 0.0
        print(f"{d.name:28s} {len(ok):8d} {len(courses) - len(ok):7d} {np.median(t):10.2f} {t.max():10.2f} {v:10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
