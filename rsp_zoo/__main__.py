"""``python -m rsp_zoo``: the same command line as the ``rsp-zoo`` console script."""

import sys

from .cli import main

sys.exit(main())
