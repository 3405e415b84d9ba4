"""``python -m ctabs`` is the ``ctabs`` command."""

import sys

from ctabs.cli import main

sys.exit(main())
