"""python-control models of the discretized servo loop, design figures, prediction vs co-simulation, regression checks, the report and the CLI."""
