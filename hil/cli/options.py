"""The ``hil`` group and the options its commands share (python-can's ``add_bus_arguments``)."""

from __future__ import annotations

import functools
import importlib
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, cast

import click

if TYPE_CHECKING:
    from drivers.registry import Registry
    from hil.config import Scenario

F = TypeVar("F", bound=Callable[..., Any])


#: The errors that are bad input, by module and class.
BAD_INPUT = (
    ("hil.config.toml", "ConfigError"),
    ("hil.control.riccati", "DesignError"),
    ("drivers.map_files", "MapError"),
)


def is_bad_input(exc: BaseException) -> bool:
    """``exc`` is one of :data:`BAD_INPUT`. A class whose module was never imported cannot have
    been raised, so none is imported here (``hil list`` does not load the controllers for it)."""
    return any(isinstance(exc, getattr(sys.modules[m], c)) for m, c in BAD_INPUT if m in sys.modules)


def bad_input_exits_2(func: F) -> F:
    """Bad input becomes one line on stderr and exit status 2, never a traceback."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except Exception as exc:
            if not is_bad_input(exc):
                raise
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)

    return cast(F, wrapper)


class FiniteFloat(click.ParamType):
    """A finite number, above ``min`` (or at least ``min``, with ``inclusive``); click's
    ``FloatRange`` lets ``nan`` through, which no comparison refuses."""

    name = "float"

    def __init__(self, min: float = 0.0, inclusive: bool = False) -> None:
        self.min = min
        self.inclusive = inclusive

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number.", param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        if number < self.min or (number == self.min and not self.inclusive):
            bound = "at least" if self.inclusive else "more than"
            self.fail(f"{value!r} must be {bound} {self.min:g}.", param, ctx)
        return number


#: A duration, a rate, a size: finite and positive.
POSITIVE = FiniteFloat()
#: A TCP port.
PORT = click.IntRange(1, 65535)


class RegistryChoice(click.ParamType):
    """A name from a registry (``"module:NAME"``), imported when a value is converted: the
    registry imports the implementation it names, and ``--help`` imports none of them."""

    name = "name"

    def __init__(self, registry: str) -> None:
        self.location = registry

    @property
    def registry(self) -> Registry[Any]:
        from drivers.registry import registry_at

        return registry_at(self.location)

    def get_metavar(self, param: click.Parameter, ctx: click.Context) -> str:
        return "NAME"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> str:
        if value == "" or value in self.registry:  # ("": not given, a default decided later)
            return str(value)
        known = ", ".join(repr(n) for n in self.registry.names())
        self.fail(f"{value!r} is not one of {known}.", param, ctx)


class LazyGroup(click.Group):
    """A group whose commands are imported when one is asked for (click's documented lazy
    loading): ``hil --version`` and ``hil list`` do not import what ``hil run`` needs.

    ``modules`` maps a command's name to the module that defines it with ``@main.command()``;
    ``helpers`` a command's name to a function (``"module:name"``) called with the command's
    arguments before that import.
    """

    def __init__(
        self, *args: Any, modules: dict[str, str], helpers: dict[str, str] | None = None, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.modules = modules
        self.helpers = helpers or {}

    def resolve_command(
        self, ctx: click.Context, args: list[str]
    ) -> tuple[str | None, click.Command | None, list[str]]:
        # A command's helper starts before its module is imported (a help text needs none).
        helper = self.helpers.get(args[0]) if args else None
        if helper is not None and not {"-h", "--help"} & set(args[1:]):
            module, _, name = helper.partition(":")
            getattr(importlib.import_module(module), name)(args[1:])
        return super().resolve_command(ctx, args)

    def main(self, *args: Any, **kwargs: Any) -> Any:
        """click's ``main``, with a usage error as one line (click shows three to six: the
        usage, a hint and the error), exit status 2 as click's."""
        kwargs["standalone_mode"] = False
        try:
            returned = super().main(*args, **kwargs)
        except click.UsageError as exc:
            path = exc.ctx.command_path if exc.ctx is not None else "hil"
            click.echo(f"error: {path}: {exc.format_message()} (see {path} --help)", err=True)
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("Aborted!", err=True)
            sys.exit(1)
        sys.exit(returned if isinstance(returned, int) else 0)

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*self.commands, *self.modules})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands and cmd_name in self.modules:
            importlib.import_module(self.modules[cmd_name])
        return super().get_command(ctx, cmd_name)


def print_version(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    """``hil --version``: the package version and, from a checkout, its git commit."""
    if not value or ctx.resilient_parsing:
        return
    from hil.version import version_line

    click.echo(version_line())
    ctx.exit()


#: Each command's module (one module per command group).
COMMAND_MODULES = {
    **dict.fromkeys(("run", "suite", "soak"), "hil.cli.bench"),
    **dict.fromkeys(("validate", "identify"), "hil.cli.ident"),
    "list": "hil.cli.listing",
    "perf": "hil.cli.perf",
    **dict.fromkeys(("plot", "report", "compare"), "hil.cli.report"),
    **dict.fromkeys(("emulate", "dbc", "wire"), "hil.cli.rig"),
    "sweep": "hil.cli.sweep",
    "view": "hil.cli.view",
}


def prestart_recording(args: Sequence[str]) -> None:
    """``hil run ARGS``'s recording process, started before the run's own imports (unless ARGS
    say ``--no-record``), so that it imports rerun on the other core meanwhile."""
    if "--no-record" not in args:
        from hil.data.recorder import prestart

        prestart()


#: What a command starts first, with its arguments, before its module's imports.
COMMAND_HELPERS = {"run": "hil.cli.options:prestart_recording"}


@click.group(
    cls=LazyGroup,
    modules=COMMAND_MODULES,
    helpers=COMMAND_HELPERS,
    context_settings={"help_option_names": ["-h", "--help"]},
)
@click.option(
    "--version",
    is_flag=True,
    expose_value=False,
    is_eager=True,
    callback=print_version,
    help="Show the version.",
)
def main() -> None:
    """Hardware-in-the-loop bench for a road spreader's spreading-width actuator."""


def bench_option(func: F) -> F:
    """``--bench FILE``."""
    return click.option(
        "--bench",
        "bench_file",
        type=click.Path(path_type=Path),
        default=None,
        help="Bench file (default: ./bench.toml, else the packaged one).",
    )(func)


def force_option(func: F) -> F:
    """``--force``: replace an existing output file, if hil wrote it
    (:func:`hil.data.files.claim_file`)."""
    return click.option(
        "--force", is_flag=True, help="Replace an existing output file, if it is one hil wrote."
    )(func)


def out_option(what: str = "Output folder") -> Callable[[F], F]:
    """``--out DIR`` and ``--force`` (an existing folder is never replaced without it)."""

    def decorate(func: F) -> F:
        func = click.option(
            "--force", is_flag=True, help="Replace --out if it is an earlier output folder of hil."
        )(func)
        return click.option(
            "--out",
            type=click.Path(path_type=Path),
            default=None,
            help=f"{what} (default: a new one under runs/; an existing one is refused).",
        )(func)

    return decorate


def bus_option(func: F) -> F:
    """``--bus INTERFACE:CHANNEL``."""
    return click.option(
        "--bus", default=None, help="INTERFACE:CHANNEL of the CAN bus (default: [can] bus of the bench)."
    )(func)


def registry_option(name: str, registry: str, default: str, what: str) -> Callable[[F], F]:
    """``--NAME``: a name from a registry, checked when the value is converted.

    Parameters
    ----------
    name : str
        The option (``drive``); its help points to ``hil list NAMEs``.
    registry : str
        The registry, ``"module:NAME"`` (imported then, not when the option is declared).
    default : str
        The default name (``""``: decided later, not shown).
    what : str
        The help text's start.
    """
    return click.option(
        f"--{name}",
        type=RegistryChoice(registry),
        default=default,
        show_default=bool(default),
        help=f"{what} (hil list {name}s).",
    )


#: ``--drive`` from the drive registry.
drive_option = registry_option(
    "drive", "drivers.base:DRIVES", "sim", "The simulated actuator, or a drive on a CAN bus, in real time"
)
#: ``--controller`` from the controller registry (default: the scenario's own).
controller_option = registry_option(
    "controller", "hil.control:CONTROLLERS", "", "The controller (default: the scenario's, else fast-sdre)"
)
#: ``--estimator`` from the estimator registry.
estimator_option = registry_option("estimator", "estimators.base:ESTIMATORS", "kf", "The estimator")


class RecordText(click.ParamType):
    """A record's text from the command line (:func:`drivers.units.text_problem`)."""

    name = "text"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> str:
        from drivers.units import text_problem

        text = str(value)
        problem = text_problem(text)
        if problem is not None:
            self.fail(problem, param, ctx)
        return text


def record_options(func: F) -> F:
    """``--dut-serial``, ``--dut-firmware`` and ``--operator``: the records of who tested what."""
    func = click.option(
        "--operator",
        type=RecordText(),
        default=None,
        metavar="NAME",
        help="Who runs the test (default: $HIL_OPERATOR, else the login name).",
    )(func)
    func = click.option(
        "--dut-firmware", type=RecordText(), default=None, metavar="VERSION", help="Over [dut] firmware."
    )(func)
    return click.option(
        "--dut-serial", type=RecordText(), default=None, metavar="SERIAL", help="Over [dut] serial."
    )(func)


def with_dut(scenario: Scenario, serial: str | None, firmware: str | None) -> Scenario:
    """``scenario`` with ``--dut-serial`` and ``--dut-firmware`` over its bench's ``[dut]``."""
    import dataclasses

    changes = {k: v for k, v in (("serial", serial), ("firmware", firmware)) if v is not None}
    if not changes:
        return scenario
    bench = scenario.bench
    return dataclasses.replace(scenario, bench=bench.replace(dut=dataclasses.replace(bench.dut, **changes)))


def check_drive(name: str, bench: Any, bus: str | None) -> None:
    """What ``--drive NAME`` refuses of the bench (its map, its EDS), then its bus
    (:func:`check_bus`): bad input, one line, before any bus opens."""
    from drivers.base import DRIVES
    from hil.config import ConfigError

    kind = DRIVES.get(name)
    if kind.check is not None:
        try:
            kind.check(bench.can.with_bus(bus), bench.limits, bench.drive, bench.cia402)
        except ValueError as exc:
            raise ConfigError(f"--drive {name}: {exc}") from None
    if kind.uses_bus:
        check_bus(bus or bench.can.bus)


def check_bus(spec: str) -> None:
    """A bus that python-can knows and can open here, else a :class:`ConfigError` (before
    anything starts: a missing interface, driver or server is bad input, not a failed test).
    A ``virtual`` bus is in-process and always opens."""
    import logging

    import can

    from drivers.can_protocol import CanConfig, open_bus, parse_bus_spec
    from hil.config import ConfigError

    try:
        interface, _ = parse_bus_spec(spec)
    except ValueError as exc:
        raise ConfigError(f"--bus: {exc}") from None
    if interface == "virtual":
        return

    # python-can logs why an interface is unusable ("Kvaser canlib is unavailable."): gathered
    # here into the one line, not printed beside it.
    said: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: said.append(record.getMessage())  # type: ignore[method-assign]
    logger = logging.getLogger("can")
    logger.addHandler(handler)
    try:
        open_bus(CanConfig(bus=spec)).shutdown()
    except can.CanError as exc:
        raise ConfigError(f"--bus: {exc}" + "".join(f" ({m.rstrip('.')})" for m in said)) from None
    finally:
        logger.removeHandler(handler)


def out_dir(
    out: Path | None, label: str, force: bool, scenario: Scenario | None = None, **details: Any
) -> Path:
    """``--out``, or a new folder under ``runs/``: claimed (never overwritten without
    ``force``) and started with its ``provenance.json``."""
    from hil.bench.runner import new_run_dir
    from hil.data.provenance import start_folder

    origin, bench_file = details.pop("bench_origin", ""), details.pop("bench_file", "")
    return start_folder(
        out or new_run_dir(Path("runs"), label), force, scenario, origin, bench_file, **details
    )
