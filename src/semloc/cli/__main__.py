"""``python -m semloc.cli``: the same program as the ``semloc`` command."""

import sys

from semloc.cli import main

sys.exit(main())
