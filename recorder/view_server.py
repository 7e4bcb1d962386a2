"""Where a Rerun view listens: the servers of ``--serve``, the viewer of ``--spawn``.

A trial's view carries the rig's camera frames, its tactile data, gripper and pump states and,
in a replay or a fill, the estimator's estimates. Rerun's own defaults listen on every network
interface (``0.0.0.0``) with no password: the gRPC server of ``serve_grpc``, the web viewer of
``serve_web_viewer``, a spawned viewer's server. Here each listens on the address ``--bind``
names, :data:`LOOPBACK` (this computer only) unless told otherwise (docs/replay.md, "Who can
see a served view").

- :func:`serve` (``vt-replay --serve``, ``vt-view --serve``): the recording's gRPC server
  (``rr.GrpcServerSink`` bound to the address, port :data:`GRPC_PORT`) and the web viewer
  page, served by the SDK's ``rerun`` program (``--serve-web --bind``, port :data:`WEB_PORT`)
  in a child process, since the SDK's ``serve_web_viewer`` takes no address;
- :func:`spawn` (``--spawn``, ``vt-record --rerun``): the SDK's native viewer started with
  ``--bind``, and the recording connected to it.

Rerun is imported when a view is opened, not by the options (``--help`` stays fast).
"""

from __future__ import annotations

import argparse
import atexit
import ipaddress
import os
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final
from urllib.parse import quote

from schemas.errors import ConfigError

if TYPE_CHECKING:
    import rerun as rr

LOOPBACK: Final = "127.0.0.1"
"""The default address: only programs on this computer reach the view."""
GRPC_PORT: Final = 9876
"""The gRPC port of ``--serve`` and of a spawned viewer (Rerun's default)."""
WEB_PORT: Final = 9090
"""The web viewer's HTTP port (Rerun's default)."""
WEB_START_S: Final = 10.0
"""How long the web viewer may take to listen before ``--serve`` gives up on it."""

BIND_OPTION: Final[dict[str, Any]] = {
    "metavar": "ADDR",
    "help": "the address the served or spawned Rerun view listens on: 127.0.0.1 is this "
    "computer only; 0.0.0.0 shows the rig's camera, tactile data and estimates to anyone on the "
    "network, with no password (docs/replay.md)",
}
"""``--bind ADDR``: ``setting(LOOPBACK, **BIND_OPTION)``, checked with :func:`check_bind`."""

RERUN_VIEWER: Final = "spawn"
"""``--rerun`` given without a value: a new Rerun viewer."""
RERUN_URL_PREFIXES: Final = ("rerun://", "rerun+http://", "rerun+https://")
"""``--rerun URL``: stream to the Rerun viewer or server listening there."""
RERUN_HELP: Final = (
    "Rerun view: a new viewer (no value), FILE.rrd (must not exist), or a rerun+http:// URL "
    "(default: off)"
)


def add_rerun_option(parser: argparse.ArgumentParser) -> None:
    """``--rerun [DEST]``, as every command that shows a view has it: no value opens a viewer
    (:data:`RERUN_VIEWER`), else a FILE.rrd or a URL (:data:`RERUN_URL_PREFIXES`)."""
    parser.add_argument(
        "--rerun", nargs="?", const=RERUN_VIEWER, default=None, metavar="DEST", help=RERUN_HELP
    )


def is_rerun_url(destination: str) -> bool:
    return destination.startswith(RERUN_URL_PREFIXES)


def check_bind(address: str) -> None:
    """Refuse an ``--bind`` value that is not an IP address (one line)."""
    try:
        ipaddress.ip_address(address)
    except ValueError:
        raise ConfigError(
            f"--bind {address}: must be an IP address (127.0.0.1: this computer only; "
            "0.0.0.0: every network interface)"
        ) from None


def local_host(address: str) -> str:
    """The host a program on this computer reaches ``address`` by, as a URL writes it: the
    loopback for every interface (``0.0.0.0``, ``::``), IPv6 in brackets."""
    ip = ipaddress.ip_address(address)
    if ip.is_unspecified:
        return LOOPBACK
    return f"[{ip}]" if ip.version == 6 else str(ip)


class Server:
    """A served recording: its gRPC URL and the web viewer's. :meth:`stop` ends the web viewer
    (also run at exit); the gRPC server ends with the recording."""

    def __init__(self, grpc_url: str, web_url: str, web: subprocess.Popen[bytes]) -> None:
        self.grpc_url = grpc_url
        self.web_url = web_url
        self._web: subprocess.Popen[bytes] | None = web
        atexit.register(self.stop)

    def stop(self) -> None:
        web, self._web = self._web, None
        if web is None:
            return
        atexit.unregister(self.stop)
        web.terminate()
        try:
            web.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            web.kill()
            web.wait()


def serve(rec: rr.RecordingStream, *, blueprint: Any, bind: str = LOOPBACK) -> Server:
    """Serve ``rec`` over gRPC on ``bind`` and a web viewer of it on the same address.

    The gRPC server keeps what was logged for viewers that connect late, as long as ``rec``
    lives; the default blueprint goes with it. Raises when the web viewer does not start
    (a port taken, no ``rerun`` program)."""
    import rerun as rr

    sink = rr.GrpcServerSink(bind_ip=bind, port=GRPC_PORT)
    rec.set_sinks(sink)
    rec.send_blueprint(blueprint, make_active=False, make_default=True)
    web = _start_web_viewer(bind, sink.uri)
    host = f"[{bind}]" if ":" in bind else bind
    return Server(sink.uri, f"http://{host}:{WEB_PORT}/?url={quote(sink.uri, safe='')}", web)


def spawn(rec: rr.RecordingStream, *, blueprint: Any, bind: str = LOOPBACK) -> None:
    """Start the native viewer listening on ``bind`` (or use the one already on its port, as
    ``rr.spawn`` does) and stream ``rec`` to it. ``rr.spawn`` passes the viewer no address,
    so the SDK's binding it calls is called here with ``--bind``."""
    import rerun_bindings

    rerun_bindings.spawn(
        port=GRPC_PORT,
        extra_args=["--bind", bind],
        extra_env=[("RERUN_APP_ONLY", "true")],  # as rr.spawn: no analytics prompt
    )
    rec.connect_grpc(
        f"rerun+http://{local_host(bind)}:{GRPC_PORT}/proxy", default_blueprint=blueprint
    )


def _rerun_program() -> Path:
    """The SDK's ``rerun`` executable itself (not its Python wrapper, which a terminate would
    not pass on)."""
    import rerun_cli

    return Path(rerun_cli.__file__).with_name("rerun")


def _start_web_viewer(bind: str, grpc_url: str) -> subprocess.Popen[bytes]:
    """``rerun --serve-web`` for ``grpc_url``: only the web viewer's page, on ``bind``; waits
    until it listens. In this process's group, so a Ctrl-C at the terminal reaches it too."""
    cmd = [str(_rerun_program()), "--serve-web", "--bind", bind]
    cmd += ["--web-viewer-port", str(WEB_PORT), grpc_url]
    with tempfile.TemporaryFile() as log:  # the child keeps its own handle
        web = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
            env={**os.environ, "RERUN_APP_ONLY": "true"},
        )
        deadline = time.monotonic() + WEB_START_S
        while web.poll() is None and time.monotonic() < deadline:
            if _listening(local_host(bind).strip("[]"), WEB_PORT):
                time.sleep(0.2)  # a second viewer on a taken port exits at once
                if web.poll() is None:
                    return web
            time.sleep(0.05)
        web.kill()
        web.wait()
        log.seek(0)
        lines = log.read().decode("utf-8", "replace").strip().splitlines()
    last = lines[-1].strip() if lines else "no output"
    raise RuntimeError(f"the web viewer did not start on {bind}:{WEB_PORT} ({last})")


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False
