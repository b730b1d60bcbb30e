"""``python -m team_vla.cli ...``: the same command line as ``team-vla ...``."""

import sys

from team_vla.cli import main

sys.exit(main())
