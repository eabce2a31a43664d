"""Whole-laminate benchmark: sequencing and clear-transfer planning for the largest sample laminate.

    .venv/bin/python benchmarks/laminate.py [FILE] [--max-deviation MM] [--allow-reverse] [--layer L]

FILE is a laminate file or a shipped sample name (default: the shipped sample with the most
courses, ExampleRik3, 211 courses in 2 layers). Every course is planned (both directions with
--allow-reverse), the courses of each layer are ordered (nearest neighbour + 2-opt/relocate on
the estimated transfer-time matrix, refined with exactly planned transfers) and every transfer of
the chosen order and of the file order is planned tick by tick so that the tool clears the mold.

Printed: courses planned, the cycle time in file order and sequenced (deposition, transfers,
total, share of time laying tow), the time saved, and the planning time per stage (courses,
transfer matrix, ordering, final transfers). The shipped samples are digitised coarsely; the
default --max-deviation of 5 mm lets most of their courses be planned (the cell's 0.5 mm rejects
most of ExampleRik3 as "too jagged").
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from cli.common import resolve_laminate, shipped_laminates  # noqa: E402
from layla_planner.cell import load_cell  # noqa: E402
from layla_planner.laminate import index_laminate  # noqa: E402
from layla_planner.placement import Placement  # noqa: E402
from layla_planner.planner import PlanOptions  # noqa: E402
from layla_planner.sequencing import plan_laminate  # noqa: E402


def largest_sample() -> str:
    best, n_best = None, -1
    for name in shipped_laminates():
        n = len(index_laminate(resolve_laminate(name)))
        if n > n_best:
            best, n_best = name, n
    return best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("file", nargs="?", help="laminate file or shipped sample (default: the largest sample)")
    p.add_argument(
        "--max-deviation", type=float, default=5.0, metavar="MM", help="accepted fit deviation, mm (default 5)"
    )
    p.add_argument("--allow-reverse", action="store_true", help="courses may be laid in either direction")
    p.add_argument("--layer", type=int, action="append", help="only these layers")
    p.add_argument("--cell", help="cell configuration file")
    args = p.parse_args(argv)

    name = args.file or largest_sample()
    path = resolve_laminate(name)
    cell = load_cell(args.cell)
    t0 = time.perf_counter()
    robot = cell.robot_model()
    index = index_laminate(path)
    t_setup = time.perf_counter() - t0
    print(
        f"{path.name}: {index.summary().splitlines()[0].split(': ', 1)[1]}; max deviation "
        f"{args.max_deviation:g} mm; reversal {'allowed' if args.allow_reverse else 'not allowed'}"
    )
    t0 = time.perf_counter()
    lp = plan_laminate(
        index,
        cell,
        robot=robot,
        layers=args.layer,
        placement=Placement(),
        options=PlanOptions(max_deviation=args.max_deviation / 1e3),
        allow_reverse=args.allow_reverse,
    )
    wall = time.perf_counter() - t0

    n_sel = len(lp.planned) + len(lp.unplanned)
    reasons = collections.Counter(pr.reason for pr in lp.problems if (pr.layer, pr.course) in lp.unplanned)
    print(
        f"courses planned: {len(lp.planned)} of {n_sel}"
        + (f" (not plannable: {', '.join(f'{n} {r}' for r, n in reasons.most_common())})" if reasons else "")
    )
    print(f"stacking: {lp.stacking.mode} ({lp.stacking.reason})")
    for label, tl in (("file order", lp.file_order), ("sequenced ", lp.sequence)):
        kinds = collections.Counter(t.kind for t in tl.transfers)
        print(
            f"{label}: deposition {tl.deposit_time:8.1f} s, on courses {tl.course_time:8.1f} s, transfers "
            f"{tl.transfer_time:7.1f} s, total {tl.total:8.1f} s, laying tow {100 * tl.share:5.1f} % "
            f"[transfers: {', '.join(f'{n} {k}' for k, n in kinds.most_common())}]"
        )
        for err in tl.errors:
            print(f"    transfer {err}")
    base = lp.file_order
    saved = lp.saving
    print(
        f"cycle time saved: {saved:.1f} s ({100 * saved / base.total:.2f} % of the cycle, "
        f"{100 * saved / base.transfer_time:.1f} % of the transfer time)"
    )
    t = lp.times
    n_var = sum(len(v) for v in lp.planned.values())
    n_try = n_sel * (2 if args.allow_reverse else 1)
    print(
        f"planning time: {wall:.2f} s total — courses {t['courses']:.2f} s ({n_try} plans, {n_var} ok, "
        f"{1e3 * t['courses'] / max(1, n_try):.1f} ms each), transfer matrix "
        f"{t['matrix']:.2f} s, ordering {t['ordering']:.2f} s ({t['rounds']} solve rounds, "
        f"{t['exact_transfers']} transfers planned exactly), final transfers {t['transfers']:.2f} s; "
        f"sequencing + transfers {t['matrix'] + t['ordering'] + t['transfers']:.2f} s "
        f"(+{t_setup:.2f} s loading the robot and indexing)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
