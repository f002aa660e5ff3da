"""``python -m asap``: the ``asap`` command."""

import sys

from asap.cli import main

sys.exit(main())
