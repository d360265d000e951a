"""``python -m loopwatch`` runs the CLI."""

import sys

from loopwatch.cli import command

sys.exit(command())
