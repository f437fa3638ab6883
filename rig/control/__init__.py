"""Rollover-prevention control: PID and fuzzy laws, brake allocation, tuning.

The same objects run closed around the simulation (rig.studies.sil), in the fixed-rate CAN loop and on logged
data: every step takes the elapsed time as an argument and nothing reads a clock.
"""
