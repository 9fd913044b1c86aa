"""``python -m deepi2p.cli``: the ``deepi2p`` console script."""

import sys

from . import main

sys.exit(main())
