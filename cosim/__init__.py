"""Optics, scenes, the microscope camera, vision, the co-simulation loop, experiments and run output."""
