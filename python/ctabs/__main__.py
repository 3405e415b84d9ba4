"""``python -m ctabs`` is the ``ctabs`` command."""

import sys

from ctabs.app.cli import main

sys.exit(main())
