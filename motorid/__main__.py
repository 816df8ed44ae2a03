"""``python -m motorid``: the same as the ``motorid`` command."""

import sys

from motorid.cli import main

sys.exit(main())
