"""``python -m calm_viz.cli ...``: the same as ``calm-viz ...``."""

import sys

from . import main

sys.exit(main())
