"""Studies in simulation: the controller closed around the model (SIL, one run and the compiled batch),
Monte Carlo over the car's uncertainty, SIL studies, and the executors that spread them over cores."""
