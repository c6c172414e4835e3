"""``python -m uniad.cli``: the same entry point as the ``uniad`` command."""

import sys

from uniad.cli import main

sys.exit(main())
