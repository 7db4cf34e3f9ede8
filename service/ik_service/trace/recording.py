"""A Rerun recording stream with its sinks: an ``.rrd`` file, a viewer it connects to, a served one.

One :class:`Recording` per run (and one per session in per-session mode). It is used from the
tracer's logger thread only: a recording is not shared between threads.
"""

from __future__ import annotations

import logging
import os
import subprocess
import time
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb

from ik_service.trace.viewer import ViewerProcess

log = logging.getLogger(__name__)


MIN_COMPACT_S = 5.0
"""A file is compacted at close only with at least this much of the close's time left [s]
(per-session files at their session's end; not the run file at a SIGTERM)."""


def rerun_cli() -> Path:
    """The ``rerun`` command-line binary that rerun-sdk ships (package ``rerun_cli``)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def compact(path: Path, timeout_s: float = 30.0) -> bool:
    """Rewrite an ``.rrd`` file with its chunks compacted (``rerun rrd optimize``); True if done.

    Each flush of the logger thread sends one chunk per entity; compaction merges a session's
    small chunks into few large ones (the same data, loaded faster). The optimized file is
    written next to the original and renamed over it, so a reader sees one or the other. On a
    failure or after ``timeout_s`` [s] the original stays, with a warning.
    """
    tmp = path.with_name(path.name + ".compacting")
    cmd = [str(rerun_cli()), "rrd", "optimize", str(path), "-o", str(tmp)]
    try:
        subprocess.run(cmd, check=True, capture_output=True, timeout=max(timeout_s, 0.1))
        os.replace(tmp, path)
        return True
    except (OSError, subprocess.SubprocessError) as exc:
        log.warning("tracing: %s left as written (not compacted): %s", path, exc)
        tmp.unlink(missing_ok=True)
        return False


def skip_exit_flush() -> None:
    """Do not let the SDK wait for its sinks again when the process exits.

    For a shutdown that gave up waiting on a sink (:meth:`Tracer.close` with a deadline): the
    SDK's own exit handler would wait for the same unreachable viewer.
    """
    rr.unregister_shutdown()


def ensure_package_path(share_dir: Path) -> None:
    """Let the URDF loader resolve ``package://`` mesh URIs under ``share_dir``.

    example-robot-data's URDFs name meshes ``package://example-robot-data/robots/...``; Rerun's
    loader resolves packages through ``ROS_PACKAGE_PATH``. Call before the logger thread starts.
    """
    current = os.environ.get("ROS_PACKAGE_PATH", "")
    parts = [p for p in current.split(os.pathsep) if p]
    if str(share_dir) not in parts:
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join([str(share_dir), *parts])


class Recording:
    """One Rerun recording stream with its sinks.

    Args:
        application_id: Rerun application id.
        recording_id: id of the recording (also the run or session name).
        file: write the recording to this ``.rrd`` file (its folder is created).
        connect_url: stream to a viewer at this URL.
        serve_ports: ``(grpc_port, web_port)``: start a :class:`ViewerProcess` on 127.0.0.1,
            stream to it, and stop it in :meth:`close`.

    Raises:
        RuntimeError: if the viewer process cannot be started.

    """

    def __init__(
        self,
        application_id: str,
        recording_id: str,
        *,
        file: Path | None = None,
        connect_url: str | None = None,
        serve_ports: tuple[int, int] | None = None,
    ) -> None:
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self.file = file
        self.viewer: ViewerProcess | None = None
        sinks: list[Any] = []
        if file is not None:
            file.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(file))
        if connect_url is not None:
            sinks.append(rr.GrpcSink(connect_url))
        if serve_ports is not None:
            self.viewer = ViewerProcess(*serve_ports).start()
            sinks.append(rr.GrpcSink(self.viewer.grpc_url))
        self.rec.set_sinks(*sinks)
        self.rec.send_recording_name(recording_id)

    @property
    def web_url(self) -> str | None:
        """URL of the served web viewer, else None."""
        return self.viewer.web_url if self.viewer is not None else None

    def send_blueprint(self, blueprint: rrb.Blueprint) -> None:
        """Make ``blueprint`` the active and default layout."""
        self.rec.send_blueprint(blueprint, make_active=True, make_default=True)

    def close(self, timeout_s: float = 10.0) -> None:
        """Flush everything to the sinks (waiting at most ``timeout_s`` [s]) and disconnect.

        The file gets its footer and is compacted (:func:`compact`, with what is left of
        ``timeout_s``); a served viewer is stopped. A sink that cannot take the data (a viewer
        that went away) is reported as a warning, not raised.
        """
        deadline = time.monotonic() + timeout_s
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as exc:  # the SDK's way of saying a sink did not take everything
            log.warning("tracing: %s: not everything reached its sinks: %s", self.file, exc)
        finally:
            self.rec.disconnect()
            if self.viewer is not None:
                self.viewer.stop()
                self.viewer = None
        left = deadline - time.monotonic()
        if self.file is not None and self.file.exists():
            if left >= MIN_COMPACT_S:
                compact(self.file, left)
            else:  # a shutdown with a deadline: no time to compact, and no half-written copy
                log.info("tracing: %s left as written (compact it with `rerun rrd optimize "
                         "FILE -o OUT`)", self.file)  # fmt: skip
