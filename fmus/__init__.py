"""The stage FMU: its C sources, the build into an FMI 2.0 Co-Simulation .fmu, its parameters and a loader over fmpy."""
