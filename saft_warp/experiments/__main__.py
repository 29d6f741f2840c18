"""``python -m saft_warp.experiments NAME``: see :mod:`saft_warp.experiments`."""

import sys

from saft_warp.experiments import main

sys.exit(main())
