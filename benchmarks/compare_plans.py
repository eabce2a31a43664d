"""Compare two `layla plan … -o DIR` outputs course by course (a speed change must not change them).

    .venv/bin/python benchmarks/compare_plans.py BEFORE_DIR AFTER_DIR

Reads both summary.json files and every L*_C*.csv; prints, over the courses planned in both:
the largest joint difference (rad) and TCP position difference (m, forward kinematics of both
with the default cell's robot and TCP), the largest laser and time differences, courses whose
status, failure headline or message, warnings, sample count or phases differ, and the largest
relative difference of the planning figures (laydown speed, peaks, fit deviation).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from layla_planner.cell import load_cell
from layla_planner.kinematics import fk_tcp
from layla_planner.trajectory import read_csv

FIGURES = ("laydown_speed", "duration", "length", "fit_max_dev", "fit_mean_dev")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__)
        return 2
    a_dir, b_dir = Path(argv[0]), Path(argv[1])
    a = {(c["layer"], c["course"]): c for c in json.loads((a_dir / "summary.json").read_text())["courses"]}
    b = {(c["layer"], c["course"]): c for c in json.loads((b_dir / "summary.json").read_text())["courses"]}
    problems = []
    if set(a) != set(b):
        problems.append(f"different courses: {sorted(set(a) ^ set(b))[:10]}")
    cell = load_cell(None)
    robot, tcp = cell.robot_model(), cell.tcp_matrix()
    dq = dl = dt = dp = 0.0
    fig = {k: 0.0 for k in FIGURES}
    n = 0
    worst = None
    for key in sorted(set(a) & set(b)):
        ca, cb = a[key], b[key]
        if (ca["status"], ca.get("failure")) != (cb["status"], cb.get("failure")):
            problems.append(
                f"L{key[0]} C{key[1]}: {ca['status']} {ca.get('failure')} → {cb['status']} {cb.get('failure')}"
            )
            continue
        if ca.get("reason") != cb.get("reason"):
            problems.append(f"L{key[0]} C{key[1]}: message {ca.get('reason')!r} → {cb.get('reason')!r}")
        if ca["status"] != "ok":
            continue
        if ca.get("warnings") != cb.get("warnings"):
            problems.append(f"L{key[0]} C{key[1]}: warnings {ca.get('warnings')} → {cb.get('warnings')}")
        for k in FIGURES:
            fig[k] = max(fig[k], abs(ca[k] - cb[k]) / max(abs(ca[k]), 1e-300))
        ta, tb = read_csv(a_dir / ca["file"]), read_csv(b_dir / cb["file"])
        if len(ta["t"]) != len(tb["t"]) or not np.array_equal(ta["phase"], tb["phase"]):
            problems.append(f"L{key[0]} C{key[1]}: {len(ta['t'])} → {len(tb['t'])} samples or phases differ")
            continue
        d = float(np.abs(ta["q"] - tb["q"]).max())
        if d > dq:
            dq, worst = d, key
        pa, pb = fk_tcp(robot, ta["q"], tcp)[:, :3, 3], fk_tcp(robot, tb["q"], tcp)[:, :3, 3]
        dp = max(dp, float(np.linalg.norm(pa - pb, axis=1).max()))
        dl = max(dl, float(np.abs(ta["laser"] - tb["laser"]).max()))
        dt = max(dt, float(np.abs(ta["t"] - tb["t"]).max()))
        n += 1
    print(f"{n} courses planned in both ({len(a)} compared)")
    where = f" (L{worst[0]} C{worst[1]})" if worst else ""
    print(f"  max joint difference {dq:.3g} rad{where}; TCP {dp:.3g} m; laser {dl:.3g}; time {dt:.3g} s")
    print("  max relative difference: " + ", ".join(f"{k} {v:.3g}" for k, v in fig.items()))
    for p in problems[:20]:
        print("  DIFFERENT:", p)
    if len(problems) > 20:
        print(f"  … and {len(problems) - 20} more")
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
