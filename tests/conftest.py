"""Settings for the whole test suite."""

import os

import pytest

# pytest-xdist workers get COLUMNS=80 from the controller; the CLI writes piped output 160
# columns wide unless COLUMNS says otherwise (cli.common.make_console), which its tests check.
os.environ.pop("COLUMNS", None)

# Test files by their longest test (real cells, browsers, whole laminates; measured with
# --durations on the 2-core machine), longest first. pytest-xdist hands tests out in collection
# order as workers free up, so these start first and the last ones to run are short: a 75 s test
# handed out last kept one worker busy alone. Files not named keep their order after these; each
# file's tests keep theirs (module-scoped fixtures are set up once per worker as before).
LONGEST_FIRST = (
    "test_planner_farm.py",
    "test_network.py",
    "test_daemon_e2e.py",
    "test_mold_daemon.py",
    "test_daemon_faults.py",
    "test_viewer.py",
    "test_client_gone.py",
    "test_interlock.py",
    "test_report.py",
    "test_systemd.py",
    "test_daemon_commands.py",
    "test_status_view.py",
    "test_check_cli.py",
    "test_cli_start.py",
    "test_collision.py",
    "test_roller.py",
    "test_defects_daemon.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))


@pytest.fixture(scope="session")
def demo_layer3(tmp_path_factory):
    """The ``layla demo --layer 3`` shared by the tests of the xdist group ``demo``
    (:class:`demo_run.DemoRun`: watched live by test_viewer.py, reported by test_report.py)."""
    from demo_run import DemoRun

    run = DemoRun(tmp_path_factory)
    yield run
    run.close()
