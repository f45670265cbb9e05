"""Scenario files (``*.toml``), shipped with the package so ``hil run NAME`` finds them."""
