"""Studies on the car: the resumable campaign of runs, and the demo's identify-and-report over run
directories."""
