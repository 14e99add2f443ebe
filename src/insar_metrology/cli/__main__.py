"""``python -m insar_metrology.cli``."""

import sys

from insar_metrology.cli import main

sys.exit(main())
