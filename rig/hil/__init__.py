"""The hardware-in-the-loop rig: the fixed-rate CAN loop (receive, control, transmit), its scheduler and
timing budget, the session around a run, the bus and car-process plumbing, the run recorder with its trace
schema, the live model twin and telemetry."""
