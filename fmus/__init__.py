"""The StageServo FMU: C sources, build into an FMI 2.0 Co-Simulation .fmu, and a small fmpy-backed loader."""
