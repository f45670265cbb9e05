"""The ``hil`` group and the options its commands share (python-can's ``add_bus_arguments``)."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import click

from drivers.base import DRIVES
from drivers.can_protocol import parse_bus_spec
from drivers.registry import Registry
from estimators.base import ESTIMATORS
from hil.config import ConfigError
from hil.control import CONTROLLERS, DesignError

F = TypeVar("F", bound=Callable[..., Any])


def bad_input_exits_2(func: F) -> F:
    """Bad input becomes one line on stderr and exit status 2, never a traceback."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except (ConfigError, DesignError) as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)

    return cast(F, wrapper)


class RegistryChoice(click.ParamType):
    """A choice among a registry's names, looked up when first needed (the registry imports its
    implementations, which a command that does not use them should not pay for)."""

    name = "choice"

    def __init__(self, registry: Registry[Any]) -> None:
        self.registry = registry

    def get_metavar(self, param: click.Parameter, ctx: click.Context) -> str:
        return "[" + "|".join(self.registry.names()) + "]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> str:
        if value in self.registry:
            return str(value)
        known = ", ".join(repr(n) for n in self.registry.names())
        self.fail(f"{value!r} is not one of {known}.", param, ctx)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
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


def out_option(what: str = "Output folder") -> Callable[[F], F]:
    """``--out DIR``."""

    def decorate(func: F) -> F:
        return click.option(
            "--out", type=click.Path(path_type=Path), default=None, help=f"{what} (default: under runs/)."
        )(func)

    return decorate


def bus_option(func: F) -> F:
    """``--bus INTERFACE:CHANNEL``."""
    return click.option(
        "--bus", default=None, help="INTERFACE:CHANNEL of the CAN bus (default: [can] bus of the bench)."
    )(func)


def drive_option(func: F) -> F:
    """``--drive`` from the drive registry."""
    return click.option(
        "--drive",
        type=RegistryChoice(DRIVES),
        default="sim",
        show_default=True,
        help="The simulated actuator, or a drive on a CAN bus (real time).",
    )(func)


def controller_option(func: F) -> F:
    """``--controller`` from the controller registry."""
    return click.option(
        "--controller", type=RegistryChoice(CONTROLLERS), default="fast-sdre", show_default=True
    )(func)


def estimator_option(func: F) -> F:
    """``--estimator`` from the estimator registry."""
    return click.option("--estimator", type=RegistryChoice(ESTIMATORS), default="kf", show_default=True)(func)


def check_bus(spec: str) -> None:
    """A bus spec that python-can knows, else a :class:`ConfigError`."""
    try:
        parse_bus_spec(spec)
    except ValueError as exc:
        raise ConfigError(f"--bus: {exc}") from None


def out_dir(out: Path | None, label: str) -> Path:
    """``--out``, or a new folder under ``runs/``, created."""
    from hil.bench.runner import new_run_dir

    path = out or new_run_dir(Path("runs"), label)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot create the output folder: {exc}") from None
    return path
