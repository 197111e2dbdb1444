"""The stage's axes, in the order of every per-axis vector the stage FMU takes and gives."""

#: X, Y (horizontal), Z (towards the objective) and THETA (the rotary chuck), in the FMU's order.
AXES: tuple[str, ...] = ("x", "y", "z", "theta")
#: Index of each axis in that order.
AXIS_INDEX: dict[str, int] = {name: i for i, name in enumerate(AXES)}
