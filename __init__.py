"""microservo: design, simulate and verify visually servoed microscope stages.

The repository root is this package: its folders install as ``microservo.fmus``
(the stage FMU), ``microservo.controllers`` (image Jacobian and control laws),
``microservo.cosim`` (microscope, vision, the co-simulation loop) and
``microservo.analysis`` (python-control analysis, reports and the CLI).
"""

__version__ = "0.1.0"
