"""``python -m edge_buffet`` is the ``edge-buffet`` command."""

import sys

from edge_buffet.cli import main

sys.exit(main())
