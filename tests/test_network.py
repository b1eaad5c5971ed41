"""The servers a command starts listen on the loopback address only, unless `--host` names
another (explore), and nothing of theirs listens once the command has exited after Ctrl-C.
Read from the kernel's socket table (/proc/net/tcp, tcp6) for every socket the command and its
children (Rerun's viewer) hold, so an extra port on 0.0.0.0 would show up too."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.processes import Sessions

HEATVIZ = Path(sys.executable).parent / "heatviz"
LISTEN = "0A"
LOOPBACK = {"127.0.0.1", "::1"}


def _address(hex_address: str) -> tuple[str, int]:
    host, port = hex_address.split(":")
    if len(host) == 8:  # IPv4, little-endian
        ip = ".".join(str(int(host[i:i + 2], 16)) for i in (6, 4, 2, 0))
    else:  # IPv6: four little-endian 32-bit words
        words = [bytes.fromhex(host[i:i + 8])[::-1].hex() for i in range(0, 32, 8)]
        ip = ":".join("".join(words)[i:i + 4] for i in range(0, 32, 4))
        ip = "::1" if ip == "0000:0000:0000:0000:0000:0000:0000:0001" else ip
        ip = "::" if set(ip) <= {"0", ":"} else ip
    return ip, int(port, 16)


def listening() -> dict[str, tuple[str, int]]:
    """Every listening TCP socket of this machine: inode -> (address, port)."""
    out = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == LISTEN:
                out[fields[9]] = _address(fields[1])
    return out


def process_tree(pid: int) -> list[int]:
    tree, todo = [], [pid]
    while todo:
        p = todo.pop()
        tree.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
    return tree


def sockets_of(pid: int) -> set[str]:
    inodes = set()
    for p in process_tree(pid):
        for fd in Path(f"/proc/{p}/fd").glob("*"):
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if m := re.fullmatch(r"socket:\[(\d+)\]", target):
                inodes.add(m.group(1))
    return inodes


def listening_of(pid: int) -> set[tuple[str, int]]:
    table = listening()
    return {table[i] for i in sockets_of(pid) if i in table}


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


_SESSIONS = Sessions()


@pytest.fixture(autouse=True)
def _reap_servers():
    """Kill what a test's commands left running (its own checks come first)."""
    yield
    _SESSIONS.reap()


def serve_then_interrupt(args: list[str], ready: str, cwd: Path, expected_ports: int) -> tuple[set, str, int]:
    """Start `heatviz <args>`, wait for the `ready` line and for its listening sockets, send
    SIGINT; returns (what it listened on, its output, its exit status)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = _SESSIONS.popen([str(HEATVIZ), *args], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    lines, bound = [], set()
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not any(ready in line for line in lines):
            line = proc.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
        while time.monotonic() < deadline and len(bound) < expected_ports:
            bound = listening_of(proc.pid)
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return bound, "".join(lines) + rest, proc.returncode


def assert_nothing_listens_on(ports: set[int]) -> None:
    still = {(host, port) for host, port in listening().values() if port in ports}
    assert still == set()


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("net") / "r.rrd"
    subprocess.run([str(HEATVIZ), "replay", "follow-0002", "--planner", "log", "--steps", "3", "--save", str(path),
                    "--viewer", "none", "--no-progress"], check=True, capture_output=True)
    return path


@pytest.mark.parametrize("command", ["replay", "view"])
def test_the_rerun_web_viewer_listens_on_loopback_only_and_stops(command, recording, tmp_path):
    port = free_port()
    target = ["replay", "follow-0002", "--planner", "log", "--steps", "3", "--no-save"] if command == "replay" \
        else ["view", str(recording)]
    bound, out, code = serve_then_interrupt([*target, "--viewer", "web", "--web-port", str(port)],
                                            "serving the Rerun web viewer", tmp_path, expected_ports=2)
    assert code == 0, out
    assert (("127.0.0.1", port)) in bound  # the web page, and Rerun's gRPC port beside it
    assert len(bound) >= 2 and {host for host, _ in bound} <= LOOPBACK, bound
    assert_nothing_listens_on({p for _, p in bound})


def test_explore_listens_on_loopback_only_unless_told_and_stops(tmp_path):
    port = free_port()
    bound, out, code = serve_then_interrupt(["explore", "follow-0003", "--steps", "3", "--port", str(port),
                                             "--no-progress"], "serving follow-0003", tmp_path, expected_ports=1)
    assert code == 0 and "stopped the viser server" in out, out
    assert ("127.0.0.1", port) in bound and {host for host, _ in bound} <= LOOPBACK, bound
    assert "warning" not in out
    assert_nothing_listens_on({p for _, p in bound})


def test_explore_on_another_host_only_with_host_and_a_warning(tmp_path):
    port = free_port()
    bound, out, code = serve_then_interrupt(["explore", "follow-0003", "--steps", "3", "--port", str(port),
                                             "--host", "0.0.0.0", "--no-progress"], "serving follow-0003", tmp_path,
                                            expected_ports=1)
    assert code == 0, out
    assert "warning: serving on 0.0.0.0: anyone who can reach this machine can open the scene" in out
    assert ("0.0.0.0", port) in bound
    assert_nothing_listens_on({p for _, p in bound})


def test_the_address_parser_reads_the_kernel_table():
    assert _address("0100007F:1F90") == ("127.0.0.1", 8080)
    assert _address("00000000:0050") == ("0.0.0.0", 80)
    assert _address("00000000000000000000000001000000:1F90") == ("::1", 8080)
    assert _address("00000000000000000000000000000000:0016") == ("::", 22)
