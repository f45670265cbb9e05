"""Which loop steps a ``hil run``: the protocol loop, or the batch path's compiled periods.

:func:`~hil.bench.runner.run_scenario` runs the protocol loop unless it is handed a
:class:`CompiledLoop`, which takes the runs that the batch path reproduces (the simulated drive
in virtual time, no faults, a controller and estimator with compiled forms) when
``RunOptions.loop`` asks for it. ``auto`` takes it for long runs only: numba's import and its
kernels' load cost about half a second a process (``docs/testing.md``), which a run of a few
seconds of virtual time does not win back. Nothing heavy is imported here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from hil.config.toml import ConfigError

if TYPE_CHECKING:
    from hil.config import Scenario

#: ``--loop`` choices: ``auto`` takes the compiled periods from this many periods of a run on.
LOOPS = ("auto", "compiled", "protocol")
AUTO_PERIODS = 30_000


class CompiledLoop:
    """The compiled path of :func:`~hil.bench.runner.run_scenario` (``hil.bench.batch``,
    imported when a run takes it)."""

    def chosen(self, scenario: Scenario, options: Any) -> bool:
        """Whether ``options.loop`` puts this run on the compiled path.

        Raises
        ------
        ConfigError
            ``--loop compiled`` for a run it cannot take.
        """
        if options.loop == "protocol":
            return False
        periods = round(scenario.duration / scenario.bench.loop.dt)
        if options.loop == "auto" and periods < AUTO_PERIODS:
            return False
        from hil.bench.batch import compiled_refusal

        reason = compiled_refusal(scenario, options)
        if reason is not None and options.loop == "compiled":
            raise ConfigError(f"--loop compiled: {reason}; use --loop protocol")
        return reason is None

    def run(
        self,
        scenario: Scenario,
        options: Any,
        trace: Any,
        signals: Any,
        on_progress: Callable[[int], None] | None,
    ) -> Any:
        """:func:`hil.bench.batch.run_compiled`."""
        from hil.bench.batch import run_compiled

        return run_compiled(scenario, options, trace, signals, on_progress)
