"""Rerun recordings of runs and validations: entity paths, the blueprint, and reading back.

Entity paths (stable; build your own views on them), all on the duration timeline ``time``
(seconds since the run started):

=====================  ==========================================================
``/plant/x, v, i``     true state (simulation only)
``/measured/x, i``     what the drive reported
``/estimate/x, v, i``  the estimator's state
``/control/u``         the command applied (V)
``/target/x``          the move's target (m)
``/loop/jitter_us``    tick lateness
``/loop/step_time_us`` read -> command time of the period
``/loop/skipped``      periods skipped before this one (a stall)
=====================  ==========================================================

Rows reach the recording in chunks through :class:`RerunSink` (``send_columns``, one call per
entity per chunk, after the period's command has gone out), so logging does not cost the
loop its period.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.chunk

from hil.config.toml import ConfigError
from hil.data.trace import INDEX
from hil.net import wait_for_port

TIMELINE = "time"
#: The viewer's gRPC port (rerun's default).
VIEWER_PORT = 9876
NO_DISPLAY = "no display for the native rerun viewer (DISPLAY and WAYLAND_DISPLAY unset)"
#: Entity path -> trace column.
ENTITIES: dict[str, str] = {
    "/plant/x": "x",
    "/plant/v": "v",
    "/plant/i": "i",
    "/measured/x": "x_meas",
    "/measured/i": "i_meas",
    "/estimate/x": "x_hat",
    "/estimate/v": "v_hat",
    "/estimate/i": "i_hat",
    "/control/u": "u",
    "/target/x": "target",
    "/loop/jitter_us": "jitter_us",
    "/loop/step_time_us": "step_us",
    "/loop/skipped": "skipped",
}


def run_blueprint() -> rrb.Blueprint:
    """One time-series view per quantity; position shows target, measurement and estimate."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(
                name="position (m)",
                origin="/",
                contents=["/plant/x", "/measured/x", "/estimate/x", "/target/x"],
            ),
            rrb.TimeSeriesView(name="speed (m/s)", origin="/", contents=["/plant/v", "/estimate/v"]),
            rrb.TimeSeriesView(
                name="current (A)", origin="/", contents=["/plant/i", "/measured/i", "/estimate/i"]
            ),
            rrb.TimeSeriesView(name="voltage (V)", origin="/", contents=["/control/u"]),
            rrb.TimeSeriesView(name="loop timing (us)", origin="/loop"),
        ),
        collapse_panels=True,
    )


def open_recording(
    name: str, rrd: Path | None, spawn: bool = False, connect: str | None = None
) -> rr.RecordingStream:
    """A recording stream saving to ``rrd`` and/or streaming to a (spawned) viewer."""
    rec = rr.RecordingStream("hil")
    rec.send_recording_name(name)
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if rrd is not None:
        sinks.append(rr.FileSink(str(rrd)))
    if spawn:
        sinks.append(rr.GrpcSink(spawn_viewer()))
    if connect is not None:
        sinks.append(rr.GrpcSink(connect))
    if sinks:
        rec.set_sinks(*sinks)
    return rec


def has_display() -> bool:
    """Can a native viewer window open here? (Linux needs X11 or Wayland; others have one.)"""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_command(*args: str, port: int = VIEWER_PORT) -> list[str]:
    """The rerun viewer's command line, its servers bound to 127.0.0.1 only."""
    return [sys.executable, "-m", "rerun", "--bind", "127.0.0.1", "--port", str(port), *args]


def spawn_viewer(port: int = VIEWER_PORT, timeout: float = 20.0) -> str:
    """Start a native viewer (loopback only: ``rr.spawn`` listens on every interface) and
    return the gRPC URL to stream to, once it listens."""
    if not has_display():
        raise ConfigError(f"--spawn: {NO_DISPLAY}")
    # Detached (its own session): the viewer stays open after the run, as rr.spawn's does.
    proc = subprocess.Popen(
        viewer_command(port=port),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        wait_for_port(port, timeout)
    except TimeoutError:
        proc.kill()
        raise ConfigError(f"--spawn: the rerun viewer did not start on 127.0.0.1:{port}") from None
    return f"rerun+http://127.0.0.1:{port}/proxy"


def log_series(rec: rr.RecordingStream, entity: str, t: np.ndarray, values: np.ndarray) -> None:
    """Send one scalar series (NaN samples left out) on the ``time`` timeline."""
    keep = ~np.isnan(values)
    if keep.any():
        rr.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, duration=t[keep])],
            columns=rr.Scalars.columns(scalars=values[keep]),
            recording=rec,
        )


class RerunSink:
    """A :class:`~hil.data.trace.TraceSink` that logs each chunk of rows to a recording."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        rec.send_blueprint(run_blueprint())

    def tasks(self, rows: np.ndarray) -> list[Callable[[], None]]:
        # One entity per task: a send_columns call costs ~0.2 ms here, whatever its length.
        t = rows[:, INDEX["t"]]
        return [
            functools.partial(log_series, self.rec, entity, t, rows[:, INDEX[column]])
            for entity, column in ENTITIES.items()
        ]

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def read_rrd(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Scalar series of a recording: entity path -> (time s, values)."""
    try:
        reader = rerun.chunk.RrdReader(str(path))
        chunks = list(reader.stream())
    except Exception as exc:
        raise ConfigError(f"{path}: not a readable rerun recording: {exc}") from None
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for chunk in chunks:
        if TIMELINE not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" not in names:
            continue
        t = batch.column(TIMELINE).cast("int64").to_numpy() * 1e-9
        v = np.array(
            [row[0] if row else np.nan for row in batch.column("Scalars:scalars").to_pylist()], dtype=float
        )
        parts.setdefault(chunk.entity_path, []).append((t, v))
    series = {}
    for entity, pieces in parts.items():
        t = np.concatenate([p[0] for p in pieces])
        v = np.concatenate([p[1] for p in pieces])
        order = np.argsort(t, kind="stable")
        series[entity] = (t[order], v[order])
    return series
