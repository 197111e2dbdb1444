"""``python -m microservo``: the command line (the same as the ``microservo`` script)."""
from microservo.analysis.cli import entry

entry()
