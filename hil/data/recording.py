"""Rerun recordings of runs and validations: entity paths, the blueprint, and reading back.

Entity paths (stable; build your own views on them), all on the duration timeline ``time``
(seconds since the run started) and the timestamp timeline ``wall_time`` (the wall clock):

=====================  ==========================================================
``/plant/x, v, i``     true state (simulation only)
``/measured/x, i``     what the drive reported
``/estimate/x, v, i``  the estimator's state
``/control/u``         the command applied (V)
``/target/x``          the move's target (m)
``/loop/jitter_us``    tick lateness
``/loop/step_time_us`` read -> command time of the period
``/loop/skipped``      periods skipped before this one (a stall)
``/loop/stale``        1 where the sample was not used (stale, lost, rejected)
``/events``            text log: injected faults, detected faults and reactions, the end
``/events/markers``    a marker on the position plot at each event
=====================  ==========================================================

Rows reach the recording in chunks through :class:`RerunSink` (``send_columns``, one call per
entity per chunk, after the period's command has gone out), so logging does not cost the
loop its period.
"""

from __future__ import annotations

import functools
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.chunk

from hil.config.errors import ConfigError
from hil.data.recorder import NO_DISPLAY, has_display
from hil.data.trace import INDEX
from hil.net import wait_for_port

TIMELINE = "time"
#: The second timeline: when each period's measurement was read (trace.csv's ``wall_time``).
WALL_TIMELINE = "wall_time"
#: The viewer's gRPC port (rerun's default).
VIEWER_PORT = 9876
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
    "/loop/stale": "stale",
}


def run_blueprint() -> rrb.Blueprint:
    """One time-series view per quantity; position shows target, measurement and estimate."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(
                name="position (m)",
                origin="/",
                contents=[
                    "/plant/x",
                    "/measured/x",
                    "/estimate/x",
                    "/target/x",
                    "/optimal/x",
                    "/events/markers",
                ],
            ),
            rrb.TimeSeriesView(name="speed (m/s)", origin="/", contents=["/plant/v", "/estimate/v"]),
            rrb.TimeSeriesView(
                name="current (A)", origin="/", contents=["/plant/i", "/measured/i", "/estimate/i"]
            ),
            rrb.TimeSeriesView(name="voltage (V)", origin="/", contents=["/control/u", "/optimal/u"]),
            rrb.TimeSeriesView(name="loop timing (us)", origin="/loop"),
            rrb.TextLogView(name="events", origin="/events"),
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
    try:
        if connect is not None:
            sinks.append(rr.GrpcSink(connect))
        if sinks:
            rec.set_sinks(*sinks)
    except (RuntimeError, ValueError, OSError) as exc:
        raise ConfigError(f"recording: {exc}") from None
    return rec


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


def log_series(
    rec: rr.RecordingStream, entity: str, t: np.ndarray, values: np.ndarray, wall: np.ndarray | None = None
) -> None:
    """Send one scalar series (NaN samples left out) on the ``time`` timeline and, given the
    wall-clock ``wall`` (UNIX s) of each sample, on the ``wall_time`` timeline too."""
    keep = ~np.isnan(values)
    if keep.any():
        indexes = [rr.TimeColumn(TIMELINE, duration=t[keep])]
        if wall is not None:
            indexes.append(rr.TimeColumn(WALL_TIMELINE, timestamp=wall[keep]))
        rr.send_columns(
            entity,
            indexes=indexes,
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
        t, wall = rows[:, INDEX["t"]], rows[:, INDEX["wall_time"]]
        # Rows stepped ahead (the compiled path) have no wall clock: no wall_time timeline
        # (NaN timestamps there cost the recording process seconds and lost series).
        timed = wall if np.isfinite(wall).all() else None
        return [
            functools.partial(log_series, self.rec, entity, t, rows[:, INDEX[column]], timed)
            for entity, column in ENTITIES.items()
        ]

    def close(self) -> None:
        self.rec.flush()  # the stream stays open for the run's events (log_events)


def log_events(rec: rr.RecordingStream, events: list[tuple[float, str, str, float]]) -> None:
    """Events ``(t s, level, text, position m)`` as a text log on ``/events`` and as markers on
    the position plot; then close the stream. Levels: rerun's ``INFO``, ``WARN``, ``ERROR``."""
    if events:
        t = np.array([e[0] for e in events])
        rr.send_columns(
            "/events",
            indexes=[rr.TimeColumn(TIMELINE, duration=t)],
            columns=rr.TextLog.columns(text=[e[2] for e in events], level=[e[1] for e in events]),
            recording=rec,
        )
        rr.log(
            "/events/markers",
            rr.SeriesPoints(markers="cross", marker_sizes=8.0, colors=[230, 60, 60], names="event"),
            static=True,
            recording=rec,
        )
        log_series(rec, "/events/markers", t, np.array([e[3] for e in events]))
    rec.flush()
    rec.disconnect()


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


def read_events(path: Path) -> list[tuple[float, str, str]]:
    """The ``/events`` text log of a recording: ``(t s, level, text)`` in time order."""
    try:
        chunks = list(rerun.chunk.RrdReader(str(path)).stream())
    except Exception as exc:
        raise ConfigError(f"{path}: not a readable rerun recording: {exc}") from None
    events = []
    for chunk in chunks:
        if chunk.entity_path != "/events" or TIMELINE not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        t = batch.column(TIMELINE).cast("int64").to_numpy() * 1e-9
        text = batch.column("TextLog:text").to_pylist()
        level = batch.column("TextLog:level").to_pylist()
        events += [(float(a), b[0], c[0]) for a, b, c in zip(t, level, text, strict=True)]
    return sorted(events)
