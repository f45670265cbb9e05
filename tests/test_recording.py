"""Rerun recordings are written and read back: every signal of trace.csv, sample for sample."""

from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from hil.cli import main
from hil.recording import ENTITIES, read_rrd
from hil.trace import read_trace_csv


def test_recording_holds_every_trace_signal(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["run", "paper-tf2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    trace = read_trace_csv(out / "trace.csv")
    series = read_rrd(out / "run.rrd")
    trace_entities = {e: c for e, c in ENTITIES.items() if c in trace}
    assert set(trace_entities.values()) == set(trace) - {"t"}
    for entity, column in trace_entities.items():
        t, values = series[entity]
        keep = ~np.isnan(trace[column])
        np.testing.assert_allclose(t, trace["t"][keep], atol=1e-9, err_msg=entity)
        np.testing.assert_array_equal(values, trace[column][keep], err_msg=entity)
    # Loop timing is recorded too (not part of trace.csv).
    assert len(series["/loop/jitter_us"][0]) == len(trace["t"]) - 1


def test_rrd_option_and_view_rejects_a_non_recording(tmp_path):
    rrd = tmp_path / "elsewhere.rrd"
    result = CliRunner().invoke(
        main, ["run", "paper-open-loop", "--out", str(tmp_path / "r"), "--rrd", str(rrd)]
    )
    assert result.exit_code == 0, result.output
    assert "/control/u" in read_rrd(rrd)
    bogus = tmp_path / "bogus.rrd"
    bogus.write_bytes(b"not a recording")
    result = CliRunner().invoke(main, ["view", str(bogus)])
    assert result.exit_code == 2 and "not a readable rerun recording" in result.output
    result = CliRunner().invoke(main, ["view", str(tmp_path / "missing.rrd")])
    assert result.exit_code == 2 and "no such file" in result.output
