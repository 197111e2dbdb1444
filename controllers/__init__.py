"""Image Jacobian and visual-servo control laws: pure mathematics, no I/O, no FMU, no files."""
