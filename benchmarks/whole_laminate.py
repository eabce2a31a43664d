"""Whole-laminate benchmark: a file of N courses planned by `layla plan FILE -o DIR -j 0`.

    .venv/bin/python benchmarks/whole_laminate.py [--courses 1000] [--sample complexPath]

The laminate is written from a shipped sample's courses, repeated as further layers (stacked
plies on the same mold) until N courses; then the whole process — start-up, mold surface,
planning every course in one worker per CPU, CSVs and summary.json written — is timed from
outside, with its peak resident set (children included). Target (issue 11): 1000 courses in
≤ 10 s on a 2-core machine, ≤ 300 MB.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def write_laminate(sample: Path, n: int, out: Path) -> None:
    body = [line for line in sample.read_text().splitlines() if line.strip()
            and not line.strip().lower().startswith("layer")]
    lines, count, layer = [], 0, 0
    while count < n:
        layer += 1
        lines.append(f"Layer {layer}")
        for line in body:
            if line.strip().lower().startswith("course"):
                if count == n:
                    break
                count += 1
            lines.append(line)
    out.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--courses", type=int, default=1000)
    p.add_argument("--sample", default="complexPath")
    args = p.parse_args(argv)
    sample = ROOT / "layla_planner" / "data" / "laminates" / f"{args.sample}.txt"
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "big.txt"
        write_laminate(sample, args.courses, f)
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "cli", "plan", str(f), "-q", "-j", "0", "-o", f"{tmp}/out/"],
                       env=env, check=False, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        s = json.loads((Path(tmp) / "out" / "summary.json").read_text())["totals"]
    print(f"{args.courses} courses of {args.sample}: {s['planned']} planned, {s['failed']} failed")
    print(f"  whole process {wall:.1f} s (target ≤ 10 s), planning {s['wall_time']:.1f} s, "
          f"peak RSS {rss:.0f} MB (target ≤ 300 MB), load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
