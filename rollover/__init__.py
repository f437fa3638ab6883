"""What every package of the project shares and nothing else: the error classes (rollover.errors),
the settings loader (rollover.settings: frozen dataclasses from TOML, every key checked) and the
measurement-CSV reader (rollover.csvtable: calibration files, roll traces, steering profiles).

Kept apart from sim, firmware_proto, validation and rig, and free of heavy imports, so that each of them
(and the `rig` entry point before numpy and numba load) can import it without an arrow of the data flow
turning round.
"""
