"""MF4 files (ASAM MDF 4): ``hil run --mf4`` writes ``trace.mf4`` with asammdf and a bus run's
``can.mf4`` with python-can's MF4 writer. Both are read back here by the other library too
(asammdf for the bus log, python-can's MF4 reader for its frames), against the run's own
``trace.csv`` and ``can.asc``; identification reads both."""

from __future__ import annotations

import subprocess
from pathlib import Path

import can
import numpy as np
import pytest
from asammdf import MDF
from helpers import CI_BENCH, HIL, HIL_ENV, passed_in_real_time

from hil.config import ConfigError
from hil.data.readers import read_data
from hil.data.trace import COLUMNS


def hil_run(tmp_path: Path, *args: str) -> Path:
    out = tmp_path / "run"
    r = subprocess.run(
        [*HIL, "run", "paper-tf2", "--mf4", "--out", str(out), *args],
        capture_output=True, text=True, env=HIL_ENV, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    passed_in_real_time(out, r.returncode, r.stdout + r.stderr)  # (a CAN run is in real time)
    return out


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return hil_run(tmp_path_factory.mktemp("sim"))


def test_the_trace_mf4_is_the_trace_with_units_and_its_inputs(sim_run: Path) -> None:
    csv = np.genfromtxt(sim_run / "trace.csv", delimiter=",", names=True)
    with MDF(str(sim_run / "trace.mf4")) as mdf:
        assert mdf.version == "4.10"
        for name in COLUMNS:
            if name == "t" or name not in csv.dtype.names:
                continue
            signal = mdf.get(name)
            assert signal.comment, name
            np.testing.assert_array_equal(signal.timestamps, csv["t"])
            np.testing.assert_array_equal(signal.samples, csv[name])  # NaN where csv has none
        units = {name: mdf.get(name).unit for name in ("x_meas", "v_hat", "u", "i_meas", "wall_time")}
        assert units == {"x_meas": "m", "v_hat": "m/s", "u": "V", "i_meas": "A", "wall_time": "s"}
        attached = {}
        for index in range(len(mdf.attachments)):
            data, name, _md5 = mdf.extract_attachment(index)
            attached[Path(name).name] = bytes(data).decode()
    for name in ("bench.resolved.toml", "scenario.resolved.toml"):
        assert attached[name] == (sim_run / name).read_text()


@pytest.mark.realtime
def test_a_can_run_logs_its_frames_as_asam_bus_logging(tmp_path: Path) -> None:
    can_run = ["--drive", "can", "--bench", str(CI_BENCH), "--bus", "virtual:mf4", "--no-analysis"]
    out = hil_run(tmp_path, *can_run)
    asc = list(can.ASCReader(str(out / "can.asc"), relative_timestamp=False))
    mf4 = list(can.io.MF4Reader(str(out / "can.mf4")))  # python-can's own reader
    assert len(asc) == len(mf4) > 1000
    for a, b in zip(asc, mf4, strict=True):
        assert (a.arbitration_id, bytes(a.data), a.is_rx) == (b.arbitration_id, bytes(b.data), b.is_rx)
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-5)  # absolute, as the frames were
    with MDF(str(out / "can.mf4")) as mdf:  # and asammdf: the ASAM bus logging channels
        ids = mdf.get("CAN_DataFrame.ID").samples
        assert len(ids) == len(asc) and set(ids.tolist()) == {m.arbitration_id for m in asc}
    # The readers of hil validate and identify: the bus log decodes as the .asc does.
    from_mf4 = read_data(out / "can.mf4", {}, out)
    from_asc = read_data(out / "can.asc", {}, out)
    np.testing.assert_allclose(from_mf4["position"], from_asc["position"])


def test_identification_reads_the_trace_mf4_as_it_reads_the_csv(sim_run: Path) -> None:
    from hil.ident.run_data import experiment_from_run

    a, b = experiment_from_run(sim_run / "trace.mf4"), experiment_from_run(sim_run / "trace.csv")
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.u, b.u)


def test_a_file_that_is_not_mf4_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mf4"
    bad.write_bytes(b"not an MDF file at all")
    with pytest.raises(ConfigError, match="not an MF4 file asammdf reads") as info:
        read_data(bad, {}, tmp_path)
    assert "\n" not in str(info.value)


def test_the_csv_reader_agrees_with_numpy_and_pyarrow(tmp_path: Path) -> None:
    """The CSV reader reads its columns from arrow's buffers (pyarrow's own conversion imports
    pandas): a file of several blocks with empty cells reads as numpy's ``genfromtxt`` does,
    and chunked, sliced columns with nulls as pyarrow's ``to_numpy``."""
    import pyarrow as pa

    from hil.data.readers.csv import _floats, read_csv

    rng = np.random.default_rng(7)
    values = rng.standard_normal((60_000, 3))
    values[rng.random(values.shape) < 0.1] = np.nan  # (written as empty cells)
    path = tmp_path / "t.csv"
    text = "\n".join(",".join("" if np.isnan(v) else repr(float(v)) for v in row) for row in values)
    path.write_text("a,b,c\n" + text + "\n")  # (3 MB: pyarrow reads it in several chunks)
    table = read_csv(path)
    reference = np.genfromtxt(path, delimiter=",", names=True)
    for name in ("a", "b", "c"):
        np.testing.assert_array_equal(table[name], reference[name])
    for _ in range(100):
        chunks = []
        for _ in range(int(rng.integers(0, 4))):
            n = int(rng.integers(0, 30))
            cells = [None if rng.random() < 0.3 else float(v) for v in rng.standard_normal(n)]
            lo = int(rng.integers(0, n + 1))
            chunks.append(pa.array(cells, type=pa.float64()).slice(lo, int(rng.integers(0, n - lo + 1))))
        column = pa.chunked_array(chunks, type=pa.float64())
        expected = column.to_numpy(zero_copy_only=False) if len(column) else np.empty(0)
        np.testing.assert_array_equal(_floats(column), expected)


@pytest.mark.realtime
def test_the_trace_and_the_can_log_line_up_in_asammdf_alone(tmp_path: Path) -> None:
    """Each header starts at an absolute time, each time axis at 0 (the can.mf4 of a run had
    its frames at -1.8e9 s, and trace.mf4 started when it was written). Lined up by
    ``start_time + t``, the commands of can.mf4 fall at the end of their rows' steps in
    trace.mf4 (half a period at the median on a loaded machine); the headers name
    the DUT and the operator."""
    args = ["--drive", "can", "--bench", str(CI_BENCH), "--bus", "virtual:mf4-align", "--no-analysis"]
    out = hil_run(tmp_path, *args, "--dut-serial", "SN-42", "--operator", "ann")
    dt = 1e-3
    with MDF(str(out / "trace.mf4")) as trace, MDF(str(out / "can.mf4")) as bus:
        assert trace.header.author == bus.header.author == "ann" and "SN-42" in trace.header.subject
        u = trace.get("u")
        assert u.timestamps[0] == 0.0
        start = trace.header.start_time.timestamp()
        read, step = trace.get("wall_time").samples[:-1], trace.get("step_us").samples[:-1] * 1e-6
        ids = bus.get("CAN_DataFrame.ID")
        assert ids.timestamps[0] == 0.0
        frames = bus.header.start_time.timestamp() + ids.timestamps
    assert abs(start - read[0]) < 1e-5  # the header starts at the first period's read
    commands = frames[(ids.samples == 0x201) & (frames >= read[0]) & (frames <= read[-1])]
    assert len(commands) > 1000
    k = np.searchsorted(read, commands) - 1  # the row each command was computed in
    # Each command goes out at the end of its row's step after the row's read (the trace's
    # wall time; the log stamps a frame as it writes it, a lock's wait later under load).
    sent = commands - (read[k] + step[k])
    assert abs(np.median(sent)) < dt / 2 and np.percentile(sent, 90) < 3 * dt, np.percentile(sent, [50, 90])


def test_hil_validate_reads_a_runs_trace_mf4(sim_run: Path) -> None:
    from hil.ident.experiment import load_experiment

    from_mf4, from_csv = (
        load_experiment(str(sim_run / "trace.mf4")),
        load_experiment(str(sim_run / "trace.csv")),
    )
    np.testing.assert_array_equal(from_mf4.position, from_csv.position)
