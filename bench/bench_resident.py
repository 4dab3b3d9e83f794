"""Cold vs warm request latency through the resident worker: ``meshrefine bench resident`` (its
definition and options are in meshrefine_core/cli/bench/resident.py); this script only runs it.

    .venv/bin/python bench/bench_resident.py [--requests 3] [--steps 2] [--tiny] [--json PATH]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from meshrefine_core.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", "resident", *sys.argv[1:]]))
