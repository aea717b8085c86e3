"""``python -m rsp_zoo``: the same command line as the ``rsp-zoo`` console script."""

import sys

from rsp_zoo.cli._main import main

sys.exit(main())
