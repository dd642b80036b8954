"""``python -m app`` is the ``rlbmi`` command."""

import sys

from app.cli import main

sys.exit(main())
