"""``python -m rip_core.cli``: the ``rip`` command."""

import sys

from . import main

sys.exit(main())
