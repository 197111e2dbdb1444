"""python-control models of the discretized servo loop, step metrics, regression checks, reports."""
