"""Shipped car parameter sets (TOML), read with sim.load_preset."""
