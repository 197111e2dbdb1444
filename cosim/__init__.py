"""Optics, scenes, the microscope camera, SSD tracker, focus/depth, scenarios and the co-simulation master."""

__version__ = "0.1.0"
