"""``python -m loopwatch`` runs the CLI."""

import sys

from loopwatch.cli import main

sys.exit(main())
