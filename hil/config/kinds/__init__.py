"""Scenario kinds: the table that says what a scenario does (``[[moves]]``, ``[passing_car]``,
``[open_loop]``). One module each, registered in :data:`hil.config.scenario.SCENARIO_KINDS`
under its table's name; a parser turns the table into moves or voltage steps."""
