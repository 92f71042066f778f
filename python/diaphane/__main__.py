"""``python -m diaphane`` is the ``diaphane`` command."""

import sys

from .cli import main

sys.exit(main())
