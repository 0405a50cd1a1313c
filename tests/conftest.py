"""Shared fixtures: the default scenario, the LuST data, and a throwaway redis-server."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LUST_DIR = REPO.parent / "shared" / "data" / "lust"
LUST_OSM = LUST_DIR / "lust.legacy.scenario.osm"
LUST_CROP_BBOX = (6.08684, 49.59742, 6.09880, 49.60582)
DEFAULT_SCENARIO = REPO / "scenarios" / "default"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PersistentRedis:
    """A redis-server with an fsync'd append-only file in ``workdir``, on one port across restarts,
    for tests that kill -9 it (or freeze it with SIGSTOP) and check what survives."""

    def __init__(self, workdir: Path) -> None:
        binary = shutil.which("redis-server")
        if binary is None:
            pytest.fail("redis-server is not installed; `make test` installs Debian's redis-server")
        workdir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.command = [
            binary, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(workdir), "--save", "",
            "--appendonly", "yes", "--appendfsync", "always",
        ]  # fmt: skip
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.process = subprocess.Popen(self.command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2) as sock:
                    sock.sendall(b"PING\r\n")
                    if sock.recv(16).startswith(b"+PONG"):  # not "-LOADING": the AOF has been read
                        return
            except OSError:
                pass
            time.sleep(0.05)
        self.kill()
        pytest.fail(f"redis-server on port {self.port} did not start within 10 s")

    def kill(self) -> None:
        """SIGKILL: no shutdown save, only what the append-only file already holds survives."""
        if self.process is not None:
            self.process.kill()
            self.process.wait(timeout=10)
            self.process = None


@pytest.fixture(scope="session")
def default_scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The embedded default scenario: the one `make` built, or a fresh build."""
    if (DEFAULT_SCENARIO / "scenario.json").is_file():
        return DEFAULT_SCENARIO
    from simulator_bridge.synthetic_city import build_default_scenario

    out = tmp_path_factory.mktemp("scenario") / "default"
    build_default_scenario(out)
    return out


@pytest.fixture(scope="session")
def lust_osm() -> Path:
    if not LUST_OSM.is_file():
        pytest.fail(f"LuST data missing at {LUST_OSM}; ../shared/data/lust is part of the checkout layout")
    return LUST_OSM


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory: pytest.TempPathFactory):
    """A real redis-server on a free loopback port, killed at the end of the session."""
    binary = shutil.which("redis-server")
    if binary is None:
        pytest.fail("redis-server is not installed; `make test` installs Debian's redis-server")
    port = free_port()
    workdir = tmp_path_factory.mktemp("redis")
    proc = subprocess.Popen(
        [binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", "--dir", str(workdir)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("redis-server did not start within 10 s")
    yield f"redis://127.0.0.1:{port}/0"
    proc.terminate()
    proc.wait(timeout=10)
