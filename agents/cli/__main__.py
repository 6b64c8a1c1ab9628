"""`python -m agents.cli VERB ...`, how the launcher starts every process."""

import sys

from agents.cli import main

sys.exit(main())
