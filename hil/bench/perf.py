"""``hil perf``: the benchmarks, measured side by side in one run on this machine."""

from __future__ import annotations

import copy
import dataclasses
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import numpy as np
from threadpoolctl import threadpool_limits

from estimators.kalman import LinearKF
from hil.bench.runner import RunOptions, make_estimator, run_scenario
from hil.config import Bench, Move, load_bench, load_scenario
from hil.control import ClassicSDRE, FastSDRE, actuator_sdc, make_controller
from hil.data.trace import INDEX


def _stats(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns) * 1e-3
    return float(np.median(a)), float(np.percentile(a, 99))


def _interleaved(
    cases: dict[str, Callable[[int], object]], repeats: int, block: int = 50
) -> dict[str, tuple[float, float]]:
    """Time each case ``repeats`` times, in alternating blocks of ``block`` calls: load on the
    shared machine affects all cases alike, and each case runs with its own code and data in
    cache (a 1 ms LAPACK call just before a microsecond step made that step 2-4x slower)."""
    samples: dict[str, list[int]] = {name: [] for name in cases}
    perf = time.perf_counter_ns
    for start in range(0, repeats, block):
        for name, case in cases.items():
            for n in range(start, min(start + block, repeats)):
                t0 = perf()
                case(n)
                samples[name].append(perf() - t0)
    return {name: _stats(s) for name, s in samples.items()}


_RUN = ("-m", "hil", "run", "paper-tf2", "--force", "--out", "{out}")
#: What a user waits for, process start to exit (``hil`` as ``python -m hil``), against the
#: import baseline (the interpreter importing numpy, scipy.linalg and click): each case's
#: arguments and its environment over the benchmark's (which has a filled analysis cache).
STARTUP_CASES: dict[str, tuple[tuple[str, ...], dict[str, str]]] = {
    "import baseline": (("-c", "import numpy, scipy.linalg, click"), {}),
    "hil --version": (("-m", "hil", "--version"), {}),
    "hil list": (("-m", "hil", "list"), {}),
    "hil run --help": (("-m", "hil", "run", "--help"), {}),
    "hil run paper-tf2 (analysis cached)": (_RUN, {}),
    "hil run paper-tf2 (no cache)": (_RUN, {"HIL_CACHE_DIR": ""}),
}


def _median_p99(samples: dict[Any, list[float]]) -> dict[Any, tuple[float, float]]:
    return {n: (float(np.median(s)), float(np.percentile(s, 99))) for n, s in samples.items()}


def _python(args: list[str], folder: Path, **env: str) -> float:
    """Run ``python -P ARGS`` in ``folder`` as a user would (the cache in ``folder``, no
    PYTHONPATH, ``env`` over the rest); its wall time from start to exit (s)."""
    import os
    import subprocess
    import sys

    environment = {**os.environ, "HIL_CACHE_DIR": str(folder / "cache"), **env}
    environment.pop("PYTHONPATH", None)
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-P", *args], env=environment, cwd=folder, capture_output=True, text=True
    )
    if done.returncode:  # (one line, as for any bad input: the case's own last line)
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise click.ClickException(f"python {' '.join(args)}: exit status {done.returncode}: {last}")
    return time.perf_counter() - t0


def startup_benchmark(rounds: int) -> dict[str, tuple[float, float]]:
    """Each of :data:`STARTUP_CASES` ``rounds`` times, alternating (the machine's load then
    falls on all alike): wall time from process start to exit, median and p99 (s). The cached
    run reads the analysis from a cache of its own, filled by one run first."""
    samples: dict[str, list[float]] = {name: [] for name in STARTUP_CASES}
    with tempfile.TemporaryDirectory() as tmp:

        def start(name: str) -> float:
            args, changes = STARTUP_CASES[name]
            return _python([a.replace("{out}", str(Path(tmp) / "run")) for a in args], Path(tmp), **changes)

        start("hil run paper-tf2 (analysis cached)")  # fills the cache (and the OS's file cache)
        for _ in range(rounds):
            for name in STARTUP_CASES:
                samples[name].append(start(name))
    return _median_p99(samples)


#: The sweep ``hil perf`` runs on one worker and on more: 1,000 runs of 8 s on the batch path.
WORKERS_SWEEP = "production-spread"


def workers_benchmark(
    rounds: int, workers: tuple[int, ...] = (1, 2), samples: int | None = None
) -> dict[int, tuple[float, float]]:
    """``hil sweep`` of :data:`WORKERS_SWEEP` (``samples`` of its points, default all) on each
    of ``workers``, in alternating rounds, each a process as a user starts it: the sweep's own
    ``wall_s`` from its ``summary.json`` (s: from its first run handed out to its results
    joined; the pool starts while the sweep file is read, and only what is left of that start
    is in it), median and p99."""
    import json

    walls: dict[int, list[float]] = {n: [] for n in workers}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            for n in workers:
                out = Path(tmp) / f"sweep-{n}"
                command = ["-m", "hil", "sweep", WORKERS_SWEEP, "--force", "--out", str(out)]
                points = ["--samples", str(samples)] if samples else []
                _python([*command, "--workers", str(n), *points], Path(tmp))
                walls[n].append(float(json.loads((out / "summary.json").read_text())["wall_s"]))
    return _median_p99(walls)


def step_benchmarks(bench: Bench, repeats: int) -> dict[str, tuple[float, float]]:
    """Controller steps (fast vs classic SDRE) and the fast-SDRE + KF period, interleaved."""
    dt = bench.loop.dt
    sdc = actuator_sdc(bench.plant, bench.controller.sdc_v_min)
    w = bench.controller.weights
    fast = FastSDRE(sdc, w, dt, 3.0)
    classic = ClassicSDRE(sdc, w, bench.controller.sdre_position_weight)
    move = Move(0.0, 0.0, 3.0)
    rng = np.random.default_rng(0)
    states = rng.normal(size=(repeats, 3)) * [0.05, 0.05, 2.0]
    fast.plan(move, states[0])
    classic.plan(move, states[0])
    z = 0.1 + 1e-5 * rng.standard_normal(max(repeats, 200))
    kf = make_estimator("kf", bench, None, 0.1)
    assert isinstance(kf, LinearKF)
    # filterpy's filter as the KF built it (its gain schedule ran on a copy): what each period
    # would cost if filterpy's predict/update ran in the loop.
    filterpy_kf = copy.deepcopy(kf.filter)
    for n in range(200):  # past the gain's convergence (about 45 periods)
        kf.predict(1.0)
        kf.update(z[n])
    u_in = np.array([[1.0], [0.0]])

    def kf_period(n: int) -> None:
        kf.predict(1.0)
        kf.update(z[n])
        fast.command((n % 3000) * dt, kf.state)

    def filterpy_period(n: int) -> None:
        filterpy_kf.predict(u=u_in)
        filterpy_kf.update(z[n])
        fast.command((n % 3000) * dt, filterpy_kf.x[:, 0])

    friction = make_controller("friction-lqr", bench.plant, bench.controller, dt, 3.0, bench.limits)
    friction.plan(move, states[0])
    return _interleaved(
        {
            "fast-sdre step": lambda n: fast.command((n % 3000) * dt, states[n]),
            "friction-lqr step": lambda n: friction.command((n % 3000) * dt, states[n]),
            "friction-lqr plan (3 s move)": lambda n: friction.plan(move, states[n]),
            "classic sdre step": lambda n: classic.command(0.0, states[n]),
            "fast-sdre + kf period": kf_period,
            "  (with filterpy's predict+update)": filterpy_period,
            "fast-sdre plan (re-plan, table hit)": lambda n: fast.plan(move, states[n]),
        },
        repeats,
    )


def simulation_benchmark(bench: Bench, runs: int) -> dict[str, tuple[float, float]]:
    """Virtual-time ``paper-tf3`` at 1 kHz on the accurate plant: real-time factor per run,
    with and without the rerun recording, on the protocol loop and on the compiled path (its
    first run in the process loads numba's kernels: the worst figure)."""
    from hil.bench.compiled_path import CompiledLoop

    scenario = load_scenario("paper-tf3", bench)
    out: dict[str, tuple[float, float]] = {}
    cases = {
        "kf": ("kf", False, "protocol"),
        "none": ("none", False, "protocol"),
        "kf + rerun": ("kf", True, "protocol"),
        "kf + rerun, compiled": ("kf", True, "compiled"),
    }
    with tempfile.TemporaryDirectory() as tmp:
        factors: dict[str, list[float]] = {name: [] for name in cases}
        for _ in range(runs):
            for name, (est, record, loop) in cases.items():
                options = RunOptions(
                    estimator=est, record=record, out=Path(tmp) / est, analysis=False, force=True, loop=loop
                )
                outcome = run_scenario(scenario, options, compiled=CompiledLoop())
                factors[name].append(scenario.duration / outcome.metrics["wall_s"])
    for name, f in factors.items():
        a = np.asarray(f)
        out[f"paper-tf3 virtual time, {name}"] = (float(np.median(a)), float(np.percentile(a, 1)))
    return out


def realtime_benchmark(bench: Bench, seconds: float, record: bool = True, **loop: Any) -> dict[str, float]:
    """A real-time 1 kHz run of fast-sdre + kf on the simulated drive (with or without rerun;
    ``loop``: ``[loop]`` keys over the bench's, ``spin_s`` or ``priority``)."""
    from hil.config import Scenario

    bench = bench.replace(loop=dataclasses.replace(bench.loop, **loop))

    scenario = Scenario(
        name="perf-realtime",
        description="real-time loop benchmark",
        duration=seconds,
        initial_state=(0.1, 0.0, 0.0),
        moves=tuple(
            Move(t, 0.02 if n % 2 == 0 else 0.1, 1.5) for n, t in enumerate(np.arange(0.0, seconds, 2.0))
        ),
        open_loop=(),
        bench=bench.replace(limits=dataclasses.replace(bench.limits, supply_voltage=100.0)),
    )
    with tempfile.TemporaryDirectory() as tmp:
        m = run_scenario(
            scenario, RunOptions(realtime=True, record=record, out=Path(tmp), force=True)
        ).metrics
    loop, steps = m["loop"], m["step_time_us"]
    return {
        "steps": loop["steps"],
        "overruns": loop["overruns"],
        "jitter_p50_us": loop["jitter_p50_us"],
        "jitter_p99_us": loop["jitter_p99_us"],
        "jitter_max_us": loop["jitter_max_us"],
        "controller_p99_us": steps["controller_p99"],
        "estimator_p99_us": steps["estimator_p99"],
        "step_p99_us": m["loop"]["step_p99_us"],
        "fifo_and_mlock (1: applied)": float(
            loop["scheduling"]["scheduler"] == "SCHED_FIFO" and loop["scheduling"]["memory_locked"]
        ),
    }


def bare_loop_benchmark(bench: Bench, seconds: float) -> dict[str, float]:
    """The real-time clock alone for ``seconds``: sleep and spin to each tick, no work. What the
    machine gives any 1 kHz loop; the run's loop is compared with it (overruns: ticks a period
    or more late, as the loop counts them; jitter: lateness of the others)."""
    from hil.bench.clock import RealTimeClock

    dt = bench.loop.dt
    clock = RealTimeClock(dt, bench.loop.spin_s)
    clock.start()
    lateness = np.full(round(seconds / dt), np.nan)  # (NaN: a tick skipped after a late one)
    k = 0
    overruns = 0
    while k < len(lateness):
        late = clock.wait_tick(k)
        lateness[k] = late
        if late >= dt:  # skipped to the latest due tick, as the loop does
            overruns += 1
            k += int(late / dt + 1e-9)
        k += 1
    ran = lateness[np.isfinite(lateness)]
    on_time = ran[ran < dt] * 1e6
    return {
        "steps": float(len(ran)),
        "overruns": float(overruns),
        "jitter_p50_us": float(np.percentile(on_time, 50)),
        "jitter_p99_us": float(np.percentile(on_time, 99)),
        "jitter_max_us": float(on_time.max()),
    }


def batch_benchmark(sizes: tuple[int, ...], rounds: int, protocol_runs: int = 3) -> list[dict[str, Any]]:
    """The batch path against the protocol loop on ``production-spread``'s points (passing-car
    on drawn plants, the KF, fast-sdre), in alternating rounds: per-period wall time of the
    protocol loop (from its ``wall_time`` column) and of a batch of ``N`` runs (median and p99),
    and the overall run-periods per second of each (event periods and all).

    A first batch of the largest size warms the process's trace buffers (memory touched for the
    first time costs about 4 ms/MB here); its figures are kept apart as ``cold``.
    """
    from hil.bench.batch import simulate_batch
    from hil.bench.runner import simulate_run
    from hil.config.sweep import load_sweep

    points = load_sweep("production-spread", max(max(sizes), protocol_runs)).points

    def options(p: Any) -> RunOptions:
        return RunOptions(controller=p.controller, estimator=p.estimator, analysis=False, record=False)

    def batch(n: int) -> tuple[np.ndarray, float]:
        pts = points[:n]
        _, stats = simulate_batch([p.scenario for p in pts], [options(p) for p in pts], max_batch=n)
        return np.concatenate(stats.period_ns), stats.periods / stats.step_s

    rows: dict[str, dict[str, list[float]]] = {}

    def add(name: str, period_ns: np.ndarray, n: int, overall: float) -> None:
        row = rows.setdefault(
            name, {"runs": [], "median_us": [], "p99_us": [], "median_rate": [], "overall_rate": []}
        )
        median, p99 = float(np.median(period_ns)) * 1e-3, float(np.percentile(period_ns, 99)) * 1e-3
        row["runs"].append(n)
        row["median_us"].append(median)
        row["p99_us"].append(p99)
        row["median_rate"].append(n / median * 1e6)
        row["overall_rate"].append(overall)

    cold, overall = batch(max(sizes))
    add(f"batch N={max(sizes)} (cold)", cold, max(sizes), overall)
    for _ in range(rounds):
        gaps: list[np.ndarray] = []
        periods, wall = 0, 0.0
        for p in points[:protocol_runs]:
            metrics, trace = simulate_run(p.scenario, options(p))
            stamps = trace.table()[:-1, INDEX["wall_time"]]  # when each period read its measurement
            gaps.append(np.diff(stamps) * 1e9)
            periods, wall = periods + metrics["loop"]["steps"], wall + metrics["wall_s"]
        add("protocol loop", np.concatenate(gaps), 1, periods / wall)
        for n in sizes:
            period_ns, overall = batch(n)
            add(f"batch N={n}", period_ns, n, overall)
    return [{"case": name, **{k: float(np.median(v)) for k, v in row.items()}} for name, row in rows.items()]


#: Rounds of the real-time cases, one after the other in each: the VM's stalls come and go
#: within seconds, so a case run in one piece after another is compared with other minutes.
REALTIME_ROUNDS = 5


def realtime_cases(
    cases: dict[str, Callable[[float], dict[str, float]]], seconds: float, rounds: int = REALTIME_ROUNDS
) -> dict[str, dict[str, float]]:
    """Each case run for ``seconds`` in all, in ``rounds`` alternating rounds; its figures
    over them: the sums of ``steps`` and ``overruns``, the largest ``*max*``, the medians of the
    rest."""
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in cases}
    for _ in range(rounds):
        for name, case in cases.items():
            runs[name].append(case(seconds / rounds))
    merged: dict[str, dict[str, float]] = {}
    for name, figures in runs.items():
        merged[name] = {}
        for key in figures[0]:
            values = [f[key] for f in figures]
            if key in ("steps", "overruns"):
                merged[name][key] = float(sum(values))
            elif "max" in key:
                merged[name][key] = float(max(values))
            else:
                merged[name][key] = float(np.median(values))
    return merged


def run_benchmarks(
    seconds: float = 10.0,
    repeats: int = 2000,
    sim_runs: int = 7,
    starts: int = 5,
    realtime_rounds: int = REALTIME_ROUNDS,
) -> None:
    """Print every benchmark of ``hil perf``, measured side by side in this one run."""
    bench = load_bench()
    click.echo(f"start-up, process start to exit, {starts} rounds alternating (median / p99, s):")
    startup = startup_benchmark(starts)
    base = startup["import baseline"][0]
    for name, (med, p99) in startup.items():
        click.echo(f"  {name:<38} {med:9.3f} / {p99:9.3f}   {med / base:5.1f}x the baseline")
    with threadpool_limits(limits=1):
        click.echo(f"micro-benchmarks, {repeats} samples each, interleaved (median / p99, us):")
        steps = step_benchmarks(bench, repeats)
        for name, (med, p99) in steps.items():
            click.echo(f"  {name:<38} {med:9.2f} / {p99:9.2f}")
        ratio_med = steps["classic sdre step"][0] / steps["fast-sdre step"][0]
        ratio_p99 = steps["classic sdre step"][1] / steps["fast-sdre step"][1]
        click.echo(f"  classic / fast step time: {ratio_med:.0f}x at the median, {ratio_p99:.0f}x at p99")
        click.echo(f"virtual-time simulation, {sim_runs} runs each (real-time factor: median / worst 1 %):")
        factors = simulation_benchmark(bench, sim_runs)
        for name, (med, low) in factors.items():
            click.echo(f"  {name:<48} {med:6.0f}x / {low:5.0f}x")
        ratio = (
            factors["paper-tf3 virtual time, kf + rerun, compiled"][0]
            / factors["paper-tf3 virtual time, kf + rerun"][0]
        )
        click.echo(
            f"  compiled path / protocol loop (kf + rerun): {ratio:.1f}x at the median (its worst run is"
            " its first in the process: numba's kernels loaded)"
        )
    click.echo(
        f"real-time loop at {bench.loop.rate_hz:g} Hz, {seconds:g} s each in {realtime_rounds} alternating"
        " rounds (fast-sdre + kf, simulated drive; overruns and steps: the rounds' sums, the others"
        " their medians, max their max):"
    )
    spin_us = bench.loop.spin_s * 1e6
    spin_1ms = min(1e-3, 0.9 * bench.loop.dt)
    cases = realtime_cases(
        {
            "with rerun": lambda s: realtime_benchmark(bench, s, record=True),
            "without": lambda s: realtime_benchmark(bench, s, record=False),
            "no spin": lambda s: realtime_benchmark(bench, s, record=True, spin_s=0.0),
            "spin 1 ms": lambda s: realtime_benchmark(bench, s, record=True, spin_s=spin_1ms),
            "FIFO+mlock": lambda s: realtime_benchmark(bench, s, record=True, priority=50),
            "bare loop": lambda s: bare_loop_benchmark(bench, s),
        },
        seconds,
        realtime_rounds,
    )
    click.echo(f"  {'':<24}" + "".join(f"{name:>12}" for name in cases))
    for key in cases["with rerun"]:
        cells = "".join(f"{c[key]:12.2f}" if key in c else f"{'-':>12}" for c in cases.values())
        click.echo(f"  {key:<24}{cells}")
    click.echo(
        f"  (spin: the busy-wait before each tick, {spin_us:g} us unless said; FIFO+mlock: SCHED_FIFO 50"
        " and mlockall, where the OS allows; bare loop: the clock alone sleeping and spinning, no work)"
    )


#: The protocols ``hil perf --can`` runs side by side: a map of the ``can`` drive (its node)
#: or ``cia402``.
CAN_PROTOCOLS = {"actuator": 1, "spreader-ecu": 0x80, "cia402": 1}


def can_benchmark(seconds: float, protocol: str = "actuator") -> dict[str, object]:
    """A 1 kHz cyclic exchange over ``remote`` between two OS processes.

    Starts python-can-remote (a virtual bus on 127.0.0.1) and ``hil emulate`` as separate
    processes, drives the emulator from this one for ``seconds`` (the ``can`` drive on the
    signal map ``protocol``, or a CiA 402 drive: SYNC, TPDO, RPDO each period), then stops
    both. A stall of the shared machine is measured (gaps, missed TPDOs), not a reason to stop.
    """
    import tempfile

    from drivers.can_drive import CanDrive
    from drivers.can_protocol import bus_load
    from drivers.cia402 import Cia402Drive, eds_path
    from hil.bench.clock import RealTimeClock
    from hil.bench.rig import start_emulator, start_remote_bus, stop_process

    server, spec = start_remote_bus("perf")
    emulator = None
    node = CAN_PROTOCOLS[protocol]
    try:
        with tempfile.TemporaryDirectory() as folder:
            bench_file = Path(folder) / "bench.toml"
            cia402 = protocol == "cia402"
            table = "" if cia402 else f'map = "{protocol}"\n'
            bench_file.write_text(f"[can]\n{table}node_id = {node}\nwatchdog_timeout = 1.0\n")
            emulator = start_emulator(spec, bench=bench_file, drive="cia402" if cia402 else "can")
            bench = load_bench(bench_file)
            config = dataclasses.replace(bench.can.with_bus(spec), status_timeout=1.0)
            clock = RealTimeClock(bench.loop.dt, bench.loop.spin_s)
            drive: CanDrive | Cia402Drive
            if cia402:
                slack = dataclasses.replace(bench.cia402, heartbeat_timeout=2.0)
                drive = Cia402Drive(config, slack, bench.drive, bench.loop.dt, clock.now,
                                    eds_path(bench.cia402.eds), None, bench.loop.spin_s)  # fmt: skip
            else:
                drive = CanDrive(config, clock.now)
            push = 2.0 if cia402 else 6.0  # A, or V: back and forth
            drive.open()
            drive.enable()
            clock.start()
            overruns = 0
            try:
                for k in range(round(seconds / bench.loop.dt)):
                    if clock.wait_tick(k) > bench.loop.dt:
                        overruns += 1
                    drive.read()
                    drive.command(push if (k // 2000) % 2 == 0 else -push)
            finally:
                drive.disable()
                drive.close()
            figures = {**drive.can_metrics(), "bench_overruns": overruns}
            if not cia402:
                figures["bus_load"] = bus_load(config, bench.loop.rate_hz)
            return figures
    finally:
        for proc in (emulator, server):
            if proc is not None:
                stop_process(proc)


def cia402_pass_rate(
    runs: int, scenario: str = "paper-tf3", bench_file: Path | None = None
) -> dict[str, Any]:
    """The paper move over CiA 402 across three processes, ``runs`` times: python-can-remote,
    ``hil emulate --drive cia402`` and ``hil run --drive cia402`` as a user starts them (the
    packaged bench, 1 kHz, its 20 ms timeouts, unless ``bench_file``). Each run completes or
    ends in a safe stop; returned: how many completed, each run's end, and the TPDOs lost and
    late and the SYNC -> TPDO latencies (us) of every run."""
    import json
    import subprocess
    import sys
    import tempfile

    from hil.bench.rig import start_emulator, start_remote_bus, stop_process

    server, spec = start_remote_bus("pass-rate")
    emulator = None
    ends: list[str] = []
    lost: list[int] = []
    late: list[int] = []
    p50: list[float] = []
    p99: list[float] = []
    try:
        emulator = start_emulator(spec, scenario, bench=bench_file, drive="cia402")
        with tempfile.TemporaryDirectory() as folder:
            for k in range(runs):
                out = Path(folder) / f"run{k}"
                args = [
                    sys.executable,
                    "-P",
                    "-m",
                    "hil",
                    "run",
                    scenario,
                    "--drive",
                    "cia402",
                    "--bus",
                    spec,
                ]
                args += ["--out", str(out), "--no-record", "--no-analysis"]
                args += ["--bench", str(bench_file)] if bench_file is not None else []
                subprocess.run(args, capture_output=True, text=True, timeout=300)
                try:
                    metrics = json.loads((out / "metrics.json").read_text())
                except (OSError, ValueError):
                    ends.append("no metrics.json")
                    continue
                ends.append(metrics["end_reason"])
                figures = metrics.get("can") or {}
                lost.append(int(figures.get("tpdo_lost") or 0))
                late.append(int(figures.get("tpdo_late") or 0))
                latency = figures.get("sync_to_tpdo_us") or {}
                if latency.get("p50") is not None:
                    p50.append(latency["p50"])
                    p99.append(latency["p99"])
    finally:
        for proc in (emulator, server):
            if proc is not None:
                stop_process(proc)
    return {
        "runs": runs,
        "completed": sum(end == "completed" for end in ends),
        "ends": ends,
        "tpdo_lost": lost,
        "tpdo_late": late,
        "latency_p50_us": p50,
        "latency_p99_us": p99,
    }


def can_summary(figures: dict[str, Any]) -> dict[str, Any]:
    """The figures of :func:`can_benchmark` that compare across protocols: frames lost, the
    exchange's latency (command -> status, or SYNC -> TPDO) p50/p99 (us), overruns, bus load."""
    latency = figures.get("sync_to_tpdo_us") or figures.get("latency_us") or {}
    lost = figures.get("tpdo_lost", figures.get("frames_lost"))
    late = figures.get("tpdo_missed", figures.get("late_status"))
    return {
        "frames lost": lost,
        "late (missed deadline)": late,
        "latency p50 us": latency.get("p50"),
        "latency p99 us": latency.get("p99"),
        "bench overruns": figures.get("bench_overruns"),
        "bus load % (worst)": figures.get("bus_load", {}).get("load_percent_worst"),
    }
