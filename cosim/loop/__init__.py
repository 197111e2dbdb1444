"""The co-simulation loop: the master, its record, the focus servo loop, focal-stack acquisition and thermal growth."""
