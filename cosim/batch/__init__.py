"""Batches of runs: sweep files, their enumeration, workers, executors, the results table and acceptance."""
