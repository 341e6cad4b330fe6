"""``python -m gvio``: the ``gvio`` command line."""

import sys

from gvio.app.cli import main

sys.exit(main())
