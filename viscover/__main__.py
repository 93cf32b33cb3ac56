"""``python -m viscover`` is the ``viscover`` command."""

import sys

from viscover.cli import main

sys.exit(main())
