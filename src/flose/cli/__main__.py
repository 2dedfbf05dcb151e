"""``python -m flose.cli`` (e.g. under torchrun)."""

import sys

from flose.cli import main

sys.exit(main())
