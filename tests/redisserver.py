"""A real Redis server for the distributed-queue tests: Debian's redis-server on a free port, no persistence,
its files in a temporary folder. One serves the whole session (conftest's ``redis_server``): each service that
needs a broker takes a database of its own (``database()``), so services never see each other's queues, and the
lost-message test empties its own database (``flushdb``) only."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest

from support import free_port

REDIS_SERVER = shutil.which("redis-server") or "/usr/bin/redis-server"
REDIS_CLI = shutil.which("redis-cli") or "/usr/bin/redis-cli"


class RedisServer:
    def __init__(self, directory: Path):
        self.dir = directory
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.proc: subprocess.Popen | None = None
        self._next_db = 0

    @property
    def url(self) -> str:
        return self.url_for(0)

    def url_for(self, db: int) -> str:
        return f"redis://127.0.0.1:{self.port}/{db}"

    def database(self) -> int:
        """A database no one has used yet in this server (emptied, to be sure): 1, 2, ... up to 63."""
        self._next_db += 1
        if self._next_db >= 64:
            raise AssertionError("the session's redis-server has no unused database left (64)")
        assert self.cli("flushdb", db=self._next_db) == "OK"
        return self._next_db

    def start(self, timeout: float = 20.0) -> RedisServer:
        if not Path(REDIS_SERVER).exists():
            pytest.fail("redis-server is not installed (scripts/setup_system.sh installs Debian's redis-server)")
        self.proc = subprocess.Popen(
            [REDIS_SERVER, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.dir),
             "--save", "", "--appendonly", "no", "--protected-mode", "yes", "--databases", "64"],
            stdout=open(self.dir / "redis.log", "ab"), stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.cli("ping") == "PONG":
                return self
            if self.proc.poll() is not None:
                pytest.fail(f"redis-server exited: {(self.dir / 'redis.log').read_text()[-2000:]}")
            time.sleep(0.05)
        pytest.fail(f"redis-server did not answer PING within {timeout} s")

    def cli(self, *args: str, db: int = 0) -> str:
        r = subprocess.run([REDIS_CLI, "-p", str(self.port), "-n", str(db), *args], capture_output=True, text=True,
                           timeout=10)
        return r.stdout.strip()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
