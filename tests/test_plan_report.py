"""The report table of a long laminate: printed by `_print_table`'s fast path, the text must be
exactly what rich prints for the same table (wide, compact, wrapped cells, failed rows)."""

from __future__ import annotations

import io

import pytest

from cli.common import make_console
from cli.plan_cmd import _compact_table, _print_table, _wide_table
from layla_planner.batch import CourseOutcome
from layla_planner.pathsearch import Failure
from layla_planner.trajectory import TrajectoryInfo

REASONS = ["", "A5 jerk (4 ms check)", "speed ramp in the approach/retract", "A4 acceleration at 1234 mm far along"]


def _outcomes(n: int) -> list[CourseOutcome]:
    out = []
    for i in range(n):
        o = CourseOutcome(layer=1 + i // 40, course=1 + i % 40, waypoints=10, wall_time=0.01 + 0.001 * i)
        if i % 17 == 5:
            kind, failure = [
                (Failure.SHORT_COURSE, "course too short"),
                (Failure.SHAPE, "waypoints too jagged to follow"),
            ][i % 2]
            o.fail(kind, failure, failure + ": detail")
        else:
            reduced = i % 3 == 0
            o.info = TrajectoryInfo(
                length=0.02 + 0.013 * i,
                duration=1.0 + 0.1 * i,
                laydown_speed=0.1 * (0.5 if reduced else 1.0) + 1e-5 * i,
                requested_speed=0.1,
                speed_limited_by=REASONS[i % len(REASONS)] if reduced else "",
                fit_max_dev=1e-5 * (i % 50),
                fit_mean_dev=5e-6 * (i % 50),
                peak_vel_pct=[10.0 + i % 7] * 6,
                peak_acc_pct=[50.0 + i % 11] * 6,
                peak_jerk_pct=[60.0 + i % 13] * 6,
                limiting_joint=f"A{1 + i % 6}",
                planning_time=0.012,
                warnings=["w"] * (i % 4 == 1),
            )
        out.append(o)
    return out


@pytest.mark.parametrize("columns", [90, 130, 160, 220])
@pytest.mark.parametrize("make", [_wide_table, _compact_table])
def test_fast_table_is_riches_text(monkeypatch, columns, make):
    monkeypatch.setenv("COLUMNS", str(columns))
    outcomes = _outcomes(140)
    ref, fast = io.StringIO(), io.StringIO()
    make_console(ref).print(make(outcomes))
    console = make_console(fast)
    printed = []  # rows of every table rich was given
    plain_print = console.print
    monkeypatch.setattr(
        console, "print", lambda t, **kw: (printed.append(getattr(t, "row_count", 0)), plain_print(t, **kw))
    )
    _print_table(console, make, outcomes)
    assert fast.getvalue() == ref.getvalue()
    if columns >= 160 or make is _compact_table and columns >= 130:  # unshrunk: rich laid out only a few rows
        assert max(printed) < 20
        # … in a few tables: the rows with a wrapped cell are wrapped here, not each by rich
        assert len(printed) < 20
    assert len(ref.getvalue().splitlines()) > len(outcomes)  # a wrapped cell was among them
