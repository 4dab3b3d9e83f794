"""``python -m meshrefine_core.worker``: the worker's command line (the add-on and scripts run this).

The worker itself is :mod:`meshrefine_core.job.worker` (``--serve``: :mod:`meshrefine_core.job.resident`);
this module only keeps its public command.
"""

import os
import sys

from .job.worker import main

if __name__ == "__main__":
    code = main()
    if "--serve" in sys.argv:  # its last line is out: skip tearing torch down (seconds) and leave now
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
