"""``python -m robot_runtime`` runs the command line."""

import sys

from robot_runtime.cli import main

sys.exit(main())
