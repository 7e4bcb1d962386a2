"""A served or spawned Rerun view listens on the loopback unless ``--bind`` says otherwise: the
listening sockets of ``vt-view --serve`` (the process and its web viewer child), read from
/proc/net/tcp and /proc/net/tcp6, are all on 127.0.0.1; Ctrl-C ends serving cleanly."""

from __future__ import annotations

import ipaddress
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from recorder import view_server
from recorder.view_server import GRPC_PORT, WEB_PORT, check_bind, local_host
from schemas.errors import ConfigError
from tests.support.logs import write_trial_log
from tests.support.replay import run_cli

BIN = Path(sys.executable).parent


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:[") : -1])
    return inodes


def _children(pid: int) -> list[int]:
    found = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            found += [int(p) for p in f.read().split()]
    return found


def _address(hex_ip: str) -> str:
    """An address of /proc/net/tcp{,6}: little-endian 32-bit words in hex."""
    raw = bytes.fromhex(hex_ip)
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(words))


def listening(pids: list[int]) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state that one of ``pids`` holds."""
    inodes = set().union(*(_socket_inodes(p) for p in pids))
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            next(f)
            for line in f:
                fields = line.split()
                if fields[3] == "0A" and fields[9] in inodes:  # 0A: LISTEN
                    ip, port = fields[1].split(":")
                    found.add((_address(ip), int(port, 16)))
    return found


def _free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def _serve(log: Path, *extra: str) -> tuple[set[tuple[str, int]], subprocess.Popen[str], str]:
    """Start ``vt-view LOG --serve``, wait for its "serving" line; its listening sockets (with
    its children's), the process, the line."""
    if not (_free(GRPC_PORT) and _free(WEB_PORT)):
        pytest.skip(f"port {GRPC_PORT} or {WEB_PORT} is taken on this machine")
    proc = subprocess.Popen(
        [str(BIN / "vt-view"), str(log), "--serve", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    stdout = proc.stdout
    threading.Thread(target=lambda: [lines.put(x) for x in stdout], daemon=True).start()
    try:
        line = ""
        while not line.startswith("serving "):
            line = lines.get(timeout=60)
        return listening([proc.pid, *_children(proc.pid)]), proc, line
    except BaseException:
        proc.kill()
        proc.wait()
        raise


def _stop(proc: subprocess.Popen[str]) -> tuple[int, str]:
    children = _children(proc.pid)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    for child in children:  # the web viewer ended with it
        assert not Path(f"/proc/{child}").exists() or _zombie(child), child
    return proc.returncode, err


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


@pytest.mark.slow
def test_serve_listens_on_the_loopback_only_and_ctrl_c_stops_it(tmp_path: Path) -> None:
    log = tmp_path / "t.mcap"
    write_trial_log(log, seconds=1.0)
    sockets, proc, line = _serve(log)
    try:
        assert {port for _, port in sockets} == {GRPC_PORT, WEB_PORT}, sockets
        assert all(ipaddress.ip_address(ip).is_loopback for ip, _ in sockets), sockets
        assert f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy" in line
        assert f"http://127.0.0.1:{WEB_PORT}/" in line
    finally:
        code, err = _stop(proc)
    assert (code, err) == (0, ""), err


@pytest.mark.slow
def test_bind_names_the_address(tmp_path: Path) -> None:
    log = tmp_path / "t.mcap"
    write_trial_log(log, seconds=1.0)
    sockets, proc, _ = _serve(log, "--bind", "127.0.0.2")  # a loopback address, not the default
    try:
        assert sockets == {("127.0.0.2", GRPC_PORT), ("127.0.0.2", WEB_PORT)}
    finally:
        code, err = _stop(proc)
    assert (code, err) == (0, ""), err


@pytest.mark.parametrize("prog", ["vt-view", "vt-replay", "vt-record"])
def test_bind_takes_an_ip_address(prog: str, tmp_path: Path) -> None:
    log = tmp_path / "t.mcap"
    write_trial_log(log, seconds=0.5)
    args = {
        "vt-view": [log, "--serve"],
        "vt-replay": [log, "--model", tmp_path / "m.ckpt", "--serve"],
        "vt-record": ["--out", tmp_path / "raw"],
    }[prog]
    res = run_cli(prog, *args, "--bind", "localhost")
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("\n") == 1 and "--bind localhost: must be an IP address" in res.stderr
    assert not (tmp_path / "raw").exists()


def test_check_bind_and_local_host() -> None:
    for ok in ("127.0.0.1", "0.0.0.0", "::", "::1", "192.168.1.5"):
        check_bind(ok)
    with pytest.raises(ConfigError):
        check_bind("")
    assert local_host("0.0.0.0") == "127.0.0.1" and local_host("::") == "127.0.0.1"
    assert local_host("::1") == "[::1]" and local_host("10.0.0.2") == "10.0.0.2"


def test_spawn_starts_the_viewer_on_the_bind_address(monkeypatch: pytest.MonkeyPatch) -> None:
    """The native viewer cannot start here (no display): what it is started with is checked."""
    import rerun_bindings

    from recorder.view import default_blueprint, open_stream

    calls: list[dict[str, object]] = []
    monkeypatch.setattr(rerun_bindings, "spawn", lambda **kw: calls.append(kw))
    connected: list[str] = []
    rec = open_stream("spawn test")
    monkeypatch.setattr(rec, "connect_grpc", lambda url, **kw: connected.append(url))
    view_server.spawn(rec, blueprint=default_blueprint(), bind="127.0.0.1")
    view_server.spawn(rec, blueprint=default_blueprint(), bind="0.0.0.0")
    assert [c["extra_args"] for c in calls] == [["--bind", "127.0.0.1"], ["--bind", "0.0.0.0"]]
    assert connected == [f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"] * 2
