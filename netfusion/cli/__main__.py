"""`python -m netfusion.cli VERB ...`, how the launcher starts every process."""

import sys

from netfusion.cli import main

sys.exit(main())
