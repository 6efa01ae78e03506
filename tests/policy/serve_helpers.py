"""A `tau0 serve` subprocess for the tests (its output read by a thread, every wait bounded)
and `bounded`, a call on a daemon thread with a timeout (openpi-client's calls take none)."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import pytest

START_TIMEOUT = 600  # s: a cold server imports JAX, loads the run and compiles the warm-up decision
CALL_TIMEOUT = 120  # s: one request (the first decision of a connection may compile the RCS program)
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class Server:
    """A `tau0 serve` subprocess; its output lines are collected by a thread."""

    def __init__(self, args: list[str]):
        env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
        env["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"  # as tests/conftest.py sets in process
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tau0_jax.commands.cli", "serve", *args],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        line = self.wait_for(r"serve: listening on (ws://\S+)", START_TIMEOUT)
        match = re.search(r"ws://([\d.]+):(\d+)", line)
        assert match, line
        self.host, self.port = match.group(1), int(match.group(2))

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_for(self, pattern: str, timeout: float) -> str:
        """The first new output line matching `pattern` (fails on timeout or exit)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._queue.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f"no line matching {pattern!r} within {timeout} s; output:\n" + "\n".join(self.lines))
            if line is None:
                pytest.fail(
                    f"tau0 serve exited ({self.proc.poll()}) before {pattern!r}; output:\n" + "\n".join(self.lines)
                )
            self.lines.append(line)
            if re.search(pattern, line):
                return line

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)


def bounded(fn: Callable, *args, timeout: float = CALL_TIMEOUT):
    """fn(*args) on a daemon thread, failing the test if it does not return within `timeout`
    (openpi-client's calls take no timeout)."""
    out: dict = {}

    def target():
        try:
            out["value"] = fn(*args)
        except BaseException as e:  # noqa: BLE001 re-raised on the test's thread
            out["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        pytest.fail(f"{getattr(fn, '__name__', fn)} did not return within {timeout} s")
    if "error" in out:
        raise out["error"]
    return out["value"]
