"""Opening an attempt's Rerun recording from the app: the native viewer where there is a display, else Rerun's web
viewer served on 127.0.0.1 with its URL in the page (a headless server: forward the two ports to browse it).

`open` only starts the viewer; `describe` says, without blocking the redraw loop, whether it is starting, serving
(its URL) or exited (its status and the command to run by hand).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path


def rerun_executable() -> str:
    """The Rerun viewer shipped with rerun-sdk, beside this Python (else `rerun` on PATH)."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else (shutil.which("rerun") or "rerun")


def headless() -> bool:
    return not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The web viewer's page, reading the recording from the viewer's own gRPC proxy."""
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"


@dataclass
class _Viewer:
    proc: subprocess.Popen[bytes]
    command: list[str]
    url: str | None  # None: the native viewer
    web_port: int = 0
    serving: bool = False


class RerunViewers:
    """The viewers this app started, one per recording (opening it again re-uses a running one)."""

    def __init__(self) -> None:
        self._viewers: dict[Path, _Viewer] = {}

    def open(self, path: Path) -> None:
        running = self._viewers.get(path)
        if running is not None and running.proc.poll() is None:
            return
        command, url, web = [rerun_executable(), str(path)], None, 0
        if headless():
            web, grpc = _free_port(), _free_port()
            url = web_viewer_url(web, grpc)
            command += ["--web-viewer", "--web-viewer-port", str(web), "--port", str(grpc), "--bind", "127.0.0.1"]
        try:
            proc = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                env={**os.environ, "BROWSER": "true"},  # the web viewer must not try to open a browser here
                start_new_session=True,
            )
        except OSError as exc:
            raise OSError(
                f"could not start the Rerun viewer ({exc.strerror or exc}); run `{' '.join(command)}`"
            ) from exc
        self._viewers[path] = _Viewer(proc, command, url, web)

    def describe(self, path: Path) -> str | None:
        """What the page says about `path`'s viewer (None: none was opened)."""
        v = self._viewers.get(path)
        if v is None:
            return None
        status = v.proc.poll()
        if status is not None:
            return f"the Rerun viewer exited (status {status}); run `{' '.join(v.command)}`"
        if v.url is None:
            return f"opened in the Rerun viewer: `{' '.join(v.command)}`"
        if not v.serving:
            with socket.socket() as s:
                v.serving = s.connect_ex(("127.0.0.1", v.web_port)) == 0
        if not v.serving:
            return "starting the Rerun web viewer …"
        return f"Rerun web viewer (no display here): [{v.url}]({v.url})"

    def stop(self) -> None:
        for v in self._viewers.values():
            with suppress(ProcessLookupError):
                os.killpg(v.proc.pid, signal.SIGTERM)  # the `rerun` script's viewer process too
        for v in self._viewers.values():
            with suppress(subprocess.TimeoutExpired):
                v.proc.wait(timeout=10)
        self._viewers.clear()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
