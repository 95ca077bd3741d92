"""``python -m robot_runtime.dashboard``: the dashboard process (see ``cli.main``)."""

import sys

from robot_runtime.dashboard.cli import main

sys.exit(main())
