"""``python -m pneujax.cli``: the same as the ``pneujax`` command."""

import sys

from . import main

sys.exit(main())
