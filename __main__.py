"""``python -m microservo``: the command line (the same as the ``microservo`` script)."""
import sys

from microservo.analysis.cli import main

sys.exit(main())
