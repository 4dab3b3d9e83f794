"""``python -m meshrefine_core.cli``: the same as the ``meshrefine`` command."""

import sys

from . import main

if __name__ == "__main__":  # not when a spawned worker process imports it (bench robust)
    sys.exit(main())
