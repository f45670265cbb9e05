"""``hil view``: a saved recording in the rerun viewer (native, or in a browser)."""

from __future__ import annotations

import contextlib
import subprocess
import sys
from pathlib import Path

import click

from hil.bench.signals import StopRunError
from hil.cli.options import PORT, bad_input_exits_2, main
from hil.config import ConfigError


@main.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("--web", is_flag=True, help="Serve the web viewer on 127.0.0.1 instead (no display needed).")
@click.option(
    "--port", type=PORT, default=9090, show_default=True, help="HTTP port of the web viewer (--web)."
)
@click.option(
    "--grpc-port",
    type=PORT,
    default=9877,
    show_default=True,
    help="gRPC port the web viewer reads from (--web).",
)
@bad_input_exits_2
def view(recording: Path, web: bool, port: int, grpc_port: int) -> None:
    """Open a saved recording (.rrd, or a run folder's run.rrd) in the rerun viewer (native, or
    --web in a browser)."""
    from urllib.parse import quote

    from hil.bench.rig import stop_process_group
    from hil.bench.signals import stop_on_signals
    from hil.data.recorder import NO_DISPLAY, has_display
    from hil.data.recording import read_rrd, viewer_command

    if recording.is_dir():
        folder, recording = recording, recording / "run.rrd"
        if not recording.is_file():
            raise ConfigError(f"{folder}: no run.rrd in this folder (a run with --no-record writes none)")
    if not recording.is_file():
        raise ConfigError(f"{recording}: no such file")
    read_rrd(recording)  # a clear error for a file that is not a recording
    if web:
        args = viewer_command("--serve-web", "--web-viewer-port", str(port), str(recording), port=grpc_port)
        source = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
        click.echo(f"web viewer on http://127.0.0.1:{port}/?url={source}  (Ctrl-C to stop)")
    elif has_display():
        args = viewer_command(str(recording))
    else:
        raise ConfigError(f"{recording}: {NO_DISPLAY}; use --web")
    with stop_on_signals() as signals:
        try:
            # Its own process group: ``python -m rerun`` starts the viewer binary as its child.
            viewer = subprocess.Popen(args, start_new_session=True, stderr=subprocess.PIPE, text=True)
        except OSError as exc:
            raise ConfigError(f"cannot start the rerun viewer: {exc}") from None
        try:
            stderr = _wait_for(viewer)
        except StopRunError:
            signals.defer()  # a second Ctrl-C must not leave the viewer behind
            stop_process_group(viewer)
            return
    if viewer.returncode != 0:
        last = (stderr.strip().splitlines() or ["(no output)"])[-1]
        click.echo(f"error: the rerun viewer exited with status {viewer.returncode}: {last}", err=True)
        sys.exit(1)


#: The longest the main thread waits in one call for the viewer to end (s).
WAIT_SLICE_S = 0.2


def _wait_for(viewer: subprocess.Popen[str]) -> str:
    """Wait until the viewer ends; its stderr. In slices of :data:`WAIT_SLICE_S`: a stop signal
    that a library's thread receives (rerun's tokio workers leave SIGTERM and SIGINT unblocked,
    and the kernel may hand a process's signal to any such thread) only marks it for Python's
    main thread, which runs the handler when it next runs Python. Blocked in one read until
    the viewer's end, it did not: a SIGTERM to ``hil view --web`` was lost once in CI, the
    viewer still serving 15 minutes later."""
    while True:
        with contextlib.suppress(subprocess.TimeoutExpired):
            return viewer.communicate(timeout=WAIT_SLICE_S)[1]
