"""``hil sweep``: many runs over grids and random draws, on this machine or a Dask cluster."""

from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import click

from hil.cli.options import bad_input_exits_2, main, out_dir, out_option
from hil.config import ConfigError


@main.command()
@click.argument("spec")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Local processes.")
@click.option(
    "--scheduler", default=None, metavar="ADDRESS", help="A Dask scheduler (tcp://HOST:8786) instead."
)
@click.option("--resume", is_flag=True, help="Finish the sweep in --out: run only the points not done.")
@click.option(
    "--samples", type=click.IntRange(min=1), default=None, help="Draws per grid point (the file's)."
)
@click.option("--keep-runs", is_flag=True, help="Also keep each run's trace.csv and metrics.json.")
@click.option(
    "--no-batch",
    is_flag=True,
    help="Every run on the protocol loop, one at a time (the batch path's cross-check; slower).",
)
@out_option("Sweep folder")
@bad_input_exits_2
def sweep(
    spec: str,
    workers: int,
    scheduler: str | None,
    resume: bool,
    samples: int | None,
    keep_runs: bool,
    no_batch: bool,
    out: Path | None,
    force: bool,
) -> None:
    """Run the sweep SPEC (a packaged name or a .toml): results.parquet, summary.json, plots."""
    from hil.bench.signals import stop_on_signals
    from hil.bench.sweep import check_names, cluster_workers, execute, map_bounds, warm_pool
    from hil.config.sweep import load_sweep
    from hil.data import sweep_report
    from hil.data.files import write_json

    cores = os.cpu_count() or 1
    if scheduler is None:
        warm_pool(min(workers, cores))  # (its workers start while the sweep is read)
    plan = load_sweep(spec, samples)
    check_names(plan)
    if scheduler is not None and workers != 1:
        raise ConfigError("--workers and --scheduler: give one (the cluster has its own workers)")
    if scheduler is not None:
        cluster_workers(scheduler)  # a cluster that is not there: one line, before any folder
    if workers > min(len(plan.points), cores):
        capped = min(len(plan.points), cores)
        click.echo(
            f"note: --workers {workers} capped at {capped} "
            f"({len(plan.points)} points, {cores} cores: more processes would only wait)",
            err=True,
        )
        workers = capped
    definition = {
        "sweep": plan.source,
        "seed": plan.seed,
        "samples": plan.samples,
        "points": len(plan.points),
        "axes": list(plan.axes),
        "digest": plan.digest,
    }
    if resume:
        if out is None:
            raise ConfigError("--resume: give the sweep folder to finish with --out")
        if not (out / "sweep.json").is_file():
            raise ConfigError(f"--resume: {out} is not a sweep folder (no sweep.json)")
        before = json.loads((out / "sweep.json").read_text())
        if {k: before.get(k) for k in definition} != definition:
            changed = [k for k in definition if before.get(k) != definition[k]]
            raise ConfigError(
                f"--resume: {out} holds another sweep, or this one changed since "
                f"({', '.join(changed)}: not the same); start it anew in another --out"
            )
        folder = out
    else:
        folder = out_dir(out, f"sweep-{plan.name}", force, None, **definition)
        write_json(folder / "sweep.json", definition)
    # A signal after the sweep's own handling (the report) is recorded, not raised: raised, it
    # can land in a finalizer, where Python prints it as an ignored exception and goes on (seen
    # in the plots). The report is finished whole, then the sweep ends with status 1.
    with stop_on_signals() as guard:
        guard.poll()
        shown = sys.stderr if sys.stderr.isatty() else io.StringIO()  # (a log file gets no bar)
        with click.progressbar(length=len(plan.points), label=f"sweep {plan.name}", file=shown) as bar:
            outcome = execute(
                plan,
                folder,
                workers=workers,
                scheduler=scheduler,
                resume=resume,
                keep=folder / "runs" if keep_runs else None,
                batch=not no_batch,
                on_progress=bar.update,
            )
        table = sweep_report.read_results(folder)
        if table is None:
            click.echo("interrupted before the first chunk finished; --resume starts it again", err=True)
            sys.exit(1)
        report = sweep_report.summary(table, len(plan.points))
        report["wall_s"] = outcome.wall_s
        report["runs_this_time"] = outcome.done
        report["runs_per_s"] = outcome.done / outcome.wall_s if outcome.wall_s else None
        report["workers"] = outcome.workers
        report["worker_busy_fraction"] = outcome.busy_fraction
        # An interrupted sweep's plots would show a part of it, and cost seconds after a Ctrl-C.
        plots = [] if outcome.interrupted else sweep_report.plot_all(table, folder, map_bounds(plan))
        report["plots"] = [str(p) for p in plots]
        write_json(folder / "summary.json", report)
        rate = report["pass_rate"]
        click.echo(
            f"{plan.name}: {report['runs_done']} of {len(plan.points)} runs, "
            f"pass rate {'-' if rate is None else f'{100 * rate:.1f} %'}, {outcome.wall_s:.1f} s"
        )
        for name, p in report["percentiles"].items():
            click.echo(f"  {name:<24} p50 {p['p50']:.4g}  p95 {p['p95']:.4g}  max {p['max']:.4g} {p['unit']}")
        click.echo(f"  results {folder / 'results.parquet'}")
    late = guard.requested or outcome.late_signal
    if late and not outcome.interrupted:
        click.echo(f"interrupted ({late}) while the report was written; it is complete", err=True)
        sys.exit(1)
    if outcome.interrupted:
        click.echo(
            f"interrupted: {len(plan.points) - report['runs_done']} runs not done; --resume finishes them",
            err=True,
        )
        sys.exit(1)
    if report["errors"]:
        sys.exit(1)
