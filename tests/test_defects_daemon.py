"""The daemon path: a queued course with an export defect is refused by the planner process
(real processes, Zenoh on loopback, the RSI emulator) with the same message as `layla plan`."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from layla_tools.localcell import Cell

ANDRE = Path(str(resources.files("layla_planner") / "data" / "laminates" / "ExampleAndreFlat.txt"))


def test_queued_defective_course_fails_naming_the_defect(tmp_path):
    with Cell(tmp_path) as c:
        c.start_all(log=False)
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to connect")
        (job_id,) = c.enqueue([(2, 3)], source=ANDRE)
        c.resume()
        job = c.wait_final([job_id], timeout=90)[job_id]
        assert job.state == "failed", job.reason
        assert "export defect: columns sorted independently" in job.reason
        assert "--repair would fix it" in job.reason and "line 1394" in job.reason
        assert "max-deviation" not in job.reason
