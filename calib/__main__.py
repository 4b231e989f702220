"""``python -m calib``: see calib/cli.py."""

import sys

from calib.cli import main

sys.exit(main())
