"""``python -m calm_viz ...``: the same as ``calm-viz ...``."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
