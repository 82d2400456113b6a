"""`python -m demcal.cli ...`, the same as `demcal ...` (what a cluster task calls)."""

import sys

from demcal.cli.app import main

sys.exit(main())
