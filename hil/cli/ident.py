"""``hil validate`` and ``hil identify``: the model against measured data."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import click

from hil.cli.options import bad_input_exits_2, main, out_dir, out_option
from hil.config import ConfigError


def _values(identified: Path | None, settings: tuple[str, ...], option: str = "--set") -> dict[str, float]:
    """Parameter values from an ``identified.json`` and ``NAME=VALUE`` options, each checked
    against the model's own bounds (a negative mass is refused, not simulated).

    Raises
    ------
    ConfigError
        A file that is not an identified.json, a malformed option, a value out of bounds.
    """
    import json

    from hil.ident.experiment import MODEL_PARAMETERS, check_values

    values: dict[str, float] = {}
    where = ""
    if identified is not None:
        try:
            values.update(json.loads(identified.read_text())["parameters"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{identified}: not an identified.json: {exc}") from None
        where = str(identified)
        check_values(values, f"{where}: parameters")
    for item in settings:
        name, sep, number = item.partition("=")
        if not sep or name not in MODEL_PARAMETERS:
            raise ConfigError(
                f"{option} {item}: expected NAME=VALUE with NAME one of {', '.join(MODEL_PARAMETERS)}"
            )
        try:
            values[name] = float(number)
        except ValueError:
            raise ConfigError(f"{option} {item}: {number!r} is not a number") from None
        check_values({name: values[name]}, f"{option} {item}")
    return values


def _print_scores(scores: dict[str, dict[str, float]]) -> None:
    click.echo(f"  {'signal':<10} {'fit %':>10} {'rel. error %':>14}")
    for name, s in scores.items():
        click.echo(f"  {name:<10} {s['fit_percent']:>10.3f} {s['relative_error_percent']:>14.4g}")


@main.command()
@click.argument("experiment")
@click.option(
    "--identified",
    type=click.Path(path_type=Path),
    default=None,
    help="Use the parameters of an identified.json.",
)
@click.option(
    "--set", "settings", multiple=True, metavar="NAME=VALUE", help="Set a model parameter (repeatable)."
)
@out_option()
@bad_input_exits_2
def validate(
    experiment: str, identified: Path | None, settings: tuple[str, ...], out: Path | None, force: bool
) -> None:
    """Simulate the model through a measured EXPERIMENT and score it (fit %, relative error %)."""
    from hil.data.files import write_json
    from hil.ident.experiment import load_experiment
    from hil.ident.validation import log_validation, plot_validation, score, simulate

    exp = load_experiment(experiment)
    values = _values(identified, settings)
    folder = out_dir(out, f"validate-{exp.name}", force, experiment=exp.source, parameters=values)
    sim = simulate(exp, values)
    scores = score(exp, sim)
    write_json(
        folder / "validation.json",
        {"experiment": exp.source, "parameters": {**exp.model, **values}, "signals": scores},
    )
    log_validation(folder / "validation.rrd", exp, sim)
    plot_validation(folder / "validation.png", exp, sim, scores)
    click.echo(f"{exp.name}: {exp.description}")
    for note in exp.notes:
        click.echo(f"  note: {note}")
    source = (
        f"{identified} and --set"
        if identified and settings
        else (identified or ("--set" if settings else ""))
    )
    used = {**exp.model, **values}
    click.echo(
        "  parameters: "
        + ", ".join(f"{k} = {v:.6g}{' *' if k in values else ''}" for k, v in used.items())
        + (f"  (* from {source}; the rest the experiment's)" if values else "  (the experiment's)")
    )
    _print_scores(scores)
    click.echo(f"  output folder {folder}")


@main.command()
@click.argument("experiment")
@click.option("--params", default=None, help="Comma-separated parameters to fit (default: the experiment's).")
@click.option("--method", type=click.Choice(["inverse", "output-error"]), default=None)
@click.option(
    "--holdout", default=None, help="A second experiment to validate the fit on (data it did not fit)."
)
@click.option(
    "--start", "starts", multiple=True, metavar="NAME=VALUE", help="A start value of the fit (repeatable)."
)
@out_option()
@bad_input_exits_2
def identify(
    experiment: str,
    params: str | None,
    method: str | None,
    holdout: str | None,
    starts: tuple[str, ...],
    out: Path | None,
    force: bool,
) -> None:
    """Fit model parameters to a measured EXPERIMENT; write identified.json and a bench fragment."""
    from hil.data.files import write_json, write_text
    from hil.ident.experiment import MODEL_PARAMETERS, load_experiment

    exp = load_experiment(experiment)  # (bad input refused before the fits' imports, scipy.optimize)
    from hil.ident.identify import bench_fragment, report_of, undetermined
    from hil.ident.identify import identify as run_identify

    start = _values(None, starts, "--start")
    if start:
        exp = dataclasses.replace(exp, model={**exp.model, **start})
    chosen = tuple(p.strip() for p in params.split(",")) if params else None
    for p in chosen or ():
        if p not in MODEL_PARAMETERS:
            raise ConfigError(f"--params: unknown parameter {p!r} (known: {', '.join(MODEL_PARAMETERS)})")
    held = load_experiment(holdout) if holdout else None
    folder = out_dir(out, f"identify-{exp.name}", force, experiment=exp.source)
    result = run_identify(exp, chosen, method)
    report = report_of(exp, result, held)
    if not result.converged:
        write_json(folder / "identified.json", report)
        click.echo(
            f"identification did not converge: {result.message}; stopped at {result.parameters}", err=True
        )
        click.echo(f"  no bench fragment written; see {folder / 'identified.json'}", err=True)
        sys.exit(1)
    write_json(folder / "identified.json", report)
    vague = undetermined(result)
    if len(vague) == len(result.parameters):
        click.echo(
            f"{exp.name}: the data determine none of {', '.join(vague)} (each deviation as large as its "
            f"value); no bench fragment written; see {folder / 'identified.json'}",
            err=True,
        )
        sys.exit(1)
    write_text(folder / "bench-fragment.toml", bench_fragment(result))
    click.echo(f"{exp.name}: {result.method}, {result.message}")
    for note in exp.notes:
        click.echo(f"  note: {note}")
    for name, value in result.parameters.items():
        std = result.std[name]
        relative = 100 * std / abs(value) if value else float("nan")
        left_out = "  not determined: left out of the fragment" if name in vague else ""
        click.echo(f"  {name:<8} {value:12.6g}  +- {std:.3g} ({relative:.2f} %){left_out}")
    for label, per_signal in report["fit_percent"].items():
        click.echo(f"  fit % {label:<8} " + ", ".join(f"{k} {v:.3f}" for k, v in per_signal.items()))
    click.echo(f"  output folder {folder}")
