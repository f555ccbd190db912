"""``python -m formjax.cli`` runs the command line (as ``python -m formjax`` does)."""

import sys

from . import main

if __name__ == "__main__":
    sys.exit(main())
