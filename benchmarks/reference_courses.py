"""Reference courses on the emulator against the published real-robot results of the original system.

    .venv/bin/python benchmarks/reference_courses.py [--repeat N] [--out DIR]

Lays circularPath (the single arc) and simplePath (the S-course with an inflection point) on
the RSI emulator N times each (``layla demo``: planner → daemon → emulated KR C4 over UDP, about
20 s per course), analyses every record with ``layla_tools.report`` and prints, per course, the
mean path error and the maximum laydown speed error (min / median / max over the runs) next to
the published figures (0.03 mm and 1.7 mm/s for the arc, 0.05 mm and 3.5 mm/s for the S-course),
plus the speed error without the stretches disturbed by RSI events (late replies, lost packets —
on a loaded machine the emulator itself misses cycles). The last run's full report (report.md,
PNGs) is in DIR/report.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from cli.common import CommandError, make_console  # noqa: E402
from cli.report_cmd import REFERENCE_LAMINATES, find_cell_file, lay_reference  # noqa: E402
from layla_tools import report as rp  # noqa: E402
from layla_planner.cell import load_cell  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=1, metavar="N", help="runs per course (default 1)")
    ap.add_argument("--out", default="reference-bench", metavar="DIR", help="working directory")
    args = ap.parse_args()
    console = make_console()
    out = Path(args.out)
    results: dict[str, list[dict]] = {name: [] for name in REFERENCE_LAMINATES}
    t0 = time.monotonic()
    last = None
    for i in range(args.repeat):
        try:
            dirs = lay_reference(out / f"run{i + 1}", console)
        except CommandError as e:
            print(f"run {i + 1}: {e}")
            continue
        last = out / f"run{i + 1}" / "reference"
        for d in dirs:
            for csv in rp.find_records(d):
                cf = find_cell_file(csv)
                r = rp.analyse_record(csv, load_cell(cf))
                if r.name in results:
                    results[r.name].append(r.figures)
    print(f"\n{args.repeat} run(s) per course in {time.monotonic() - t0:.0f} s (emulator, this machine)\n")
    hdr = (
        f"{'course':<14} {'published':>10} {'measured mean path error mm':>30}   {'published':>10} "
        f"{'max speed error mm/s':>24} {'without RSI events':>24}"
    )
    print(hdr)
    print("-" * len(hdr))

    def mmm(xs: list[float], scale: float, nd: int) -> str:
        if not xs:
            return "-"
        return "/".join(f"{v * scale:.{nd}f}" for v in (min(xs), statistics.median(xs), max(xs)))

    for name, figs in results.items():
        desc, pe, se = rp.REFERENCE[name]
        print(
            f"{name:<14} {pe * 1e3:>10.2f} {mmm([f['path_error_mean'] for f in figs], 1e3, 4):>30}   "
            f"{se * 1e3:>10.1f} {mmm([f['speed_error_max'] for f in figs], 1e3, 2):>24} "
            f"{mmm([f['speed_error_max_quiet'] for f in figs], 1e3, 2):>24}"
        )
    print("(measured: min/median/max over the runs; the emulator has no arm dynamics, see the report)")
    if last is None:
        return 1
    from cli.main import main as layla

    layla(["report", str(last), "--out", str(out / "report")])
    return 0


if __name__ == "__main__":
    sys.exit(main())
