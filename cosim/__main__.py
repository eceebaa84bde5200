"""``python -m cosim``: the same entry point as the ``cosim`` command."""

import sys

from cosim.cli import main

sys.exit(main())
