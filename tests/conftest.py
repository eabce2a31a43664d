"""Settings for the whole test suite."""

import os

# pytest-xdist workers get COLUMNS=80 from the controller; the CLI writes piped output 160
# columns wide unless COLUMNS says otherwise (cli.common.make_console), which its tests check.
os.environ.pop("COLUMNS", None)
