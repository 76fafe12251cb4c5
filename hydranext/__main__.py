"""``python -m hydranext``."""

import sys

from hydranext.cli import main

sys.exit(main())
