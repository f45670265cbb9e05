"""Property-based tests of the scenario and bench loaders: random and broken TOML gives a
one-line error naming the file, or a scenario that runs; never another exception, never a hang."""

from __future__ import annotations

import dataclasses
import json
import math

from helpers import ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.bench.runner import RunOptions, run_scenario
from hil.config import BENCH_TABLES, ConfigError, load_bench, load_scenario, load_toml, parse_bench
from hil.control.riccati import DesignError

KEYS = {
    "": [
        "description",
        "duration",
        "initial_state",
        "notes",
        "moves",
        "open_loop",
        "passing_car",
        "faults",
        "criteria",
        "limits",
        "controller",
        "plant",
        "safety",
        "sensor",
    ],
    "moves": ["t", "target", "tf", "speed"],
    "open_loop": ["voltage", "steps"],
    "limits": ["supply_voltage", "stroke_min", "stroke_max", "clutch_current"],
    "controller": ["Q", "R", "S", "pid", "hold_position_weight"],
    "plant": ["M", "kf", "R", "L", "beta", "Fc", "Fm", "alpha", "ke"],
    "faults": ["kind", "t", "duration", "std", "probability", "value"],
    "criteria": ["final_error_max", "safe_state", "fault_detected", "no_fault"],
    "safety": ["on_sensor_loss", "retreat_position", "spike_gate"],
    "sensor": ["noise_std", "latency", "seed"],
}
scalars = st.one_of(
    st.integers(-5, 5),
    st.floats(-1e3, 1e3, allow_nan=False),
    st.sampled_from([0.0, 0.1, 2.0, -1.0, 1e9, 1e-9]),
    st.booleans(),
    st.sampled_from(["sensor-noise", "beta", "1/R", "brake", "retreat", "", "x"]),
)
values = st.one_of(
    scalars, st.lists(scalars, max_size=4), st.lists(st.lists(scalars, max_size=3), max_size=3)
)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else "nan"
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return str(v)


@st.composite
def documents(draw) -> str:
    lines = []
    for key in draw(st.lists(st.sampled_from(KEYS[""]), max_size=5, unique=True)):
        sub = KEYS.get(key)
        if sub is None:
            lines.insert(0, f"{key} = {toml_value(draw(values))}")
            continue
        header = f"[[{key}]]" if key in ("moves", "faults") else f"[{key}]"
        lines.append(header)
        for k in draw(st.lists(st.sampled_from(sub), max_size=4, unique=True)):
            lines.append(f"{k} = {toml_value(draw(values))}")
    if draw(st.booleans()):  # a well-formed core, so that valid runs happen too
        lines.insert(
            0, "duration = 0.05\n[[moves]]\ntarget = 0.05\ntf = 0.04" if not lines else "duration = 0.05"
        )
    text = "\n".join(lines)
    if draw(st.integers(0, 9)) == 0:  # broken TOML
        text = text.replace("=", "", 1) + "\n[[["
    return text


BENCH = load_bench(ROOT / "bench.toml")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(documents())
def test_random_scenarios_error_clearly_or_run(tmp_path, text):
    path = tmp_path / "random.toml"
    path.write_text(text)
    try:
        scenario = load_scenario(str(path), BENCH)
    except (ConfigError, DesignError) as exc:
        message = str(exc)
        assert ("\n" not in message and message.startswith(str(path))) or isinstance(exc, DesignError)
        return
    short = dataclasses.replace(scenario, duration=min(scenario.duration, 0.05))
    outcome = run_scenario(short, RunOptions(out=tmp_path / "run", record=False, analysis=False, force=True))
    assert outcome.metrics["loop"]["steps"] == round(short.duration / 1e-3)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(documents())
def test_random_benches_error_clearly_or_load(tmp_path, text):
    path = tmp_path / "bench.toml"
    path.write_text(text)
    try:
        document = load_toml(path)
        # scenario-only keys are not the bench's business here
        parse_bench({k: v for k, v in document.items() if k in BENCH_TABLES}, path, BENCH)
    except ConfigError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(str(path))
