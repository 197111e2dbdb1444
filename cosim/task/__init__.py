"""Microassembly tasks: two bodies, two positioners, an objective turret and a list of phases."""
