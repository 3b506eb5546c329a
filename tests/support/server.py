"""``python -m drivepi.service`` in a subprocess on a free loopback port, until stopped.

Readiness is :meth:`drivepi.clients.Client.wait_ready`; this adds what only the spawner knows: the
process died (its log says why), its resident memory, and how to stop it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from drivepi.clients import Client

STARTUP_TIMEOUT_S = 180.0  # model load on two shared CPU cores, with other tests beside it


def free_port() -> int:
    """A port nobody listens on (``--port 0`` would work but the server does not report what it got)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """``python -m drivepi.service ARGS --port <free>`` on the CPU; its log goes to a file (``log_path``).

    No ``DRIVEPI_*`` variable is inherited: the flags say everything. ``threads`` is OMP_NUM_THREADS
    (None: as this process has it).

    Example::

        with ServerProcess("--no-warmup") as server, server.client() as http:
            assert http.get("/readyz").status_code == 200
    """

    def __init__(self, *args: str, threads: int | None = 2, log_dir: Path | None = None,
                 cwd: Path | None = None) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        if log_dir is None:
            handle, name = tempfile.mkstemp(prefix="drivepi-serve-", suffix=".log")
            os.close(handle)
            self.log_path = Path(name)
        else:
            self.log_path = Path(log_dir) / f"replica-{self.port}.log"
        env = {k: v for k, v in os.environ.items() if not k.startswith("DRIVEPI_")}
        env["PYTHONUNBUFFERED"] = "1"
        if threads is not None:
            env["OMP_NUM_THREADS"] = str(threads)
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "drivepi.service", "--host", "127.0.0.1", "--port", str(self.port),
                 "--device", "cpu", "--log-level", "warning", *args],
                stdout=log, stderr=subprocess.STDOUT, env=env, cwd=cwd,
            )

    def __enter__(self) -> ServerProcess:
        try:
            return self.wait_ready()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> str:
        """``host:port``, as nginx names an upstream."""
        return f"127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return self.process.poll() is None

    def wait_ready(self, timeout: float = STARTUP_TIMEOUT_S) -> ServerProcess:
        """Until ``/readyz`` is 200; RuntimeError with the log if the process exits or the time runs out."""
        deadline = time.monotonic() + timeout
        with Client(self.url, timeout=5) as client:
            while True:
                if not self.alive():
                    raise RuntimeError(f"server exited with {self.process.returncode}:\n{self.log()}")
                try:
                    client.wait_ready(timeout=min(1.0, max(0.0, deadline - time.monotonic())))
                    return self
                except TimeoutError:
                    if time.monotonic() >= deadline:
                        raise RuntimeError(f"server not ready after {timeout:.0f} s:\n{self.log()}") from None

    def client(self, **kwargs) -> httpx.Client:
        """A plain httpx client on the server (tests that check the HTTP layer itself)."""
        return httpx.Client(base_url=self.url, timeout=kwargs.pop("timeout", 60.0), **kwargs)

    def children(self) -> list[int]:
        """The server's child processes (its engine core), spawned by whichever of its threads."""
        tasks = Path(f"/proc/{self.process.pid}/task")
        return [int(pid) for task in tasks.iterdir() for pid in (task / "children").read_text().split()]

    def terminate(self) -> None:
        """SIGTERM: the server drains, then exits 0."""
        self.process.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL: a crash, not a drain."""
        if self.alive():
            self.process.kill()
            self.process.wait()

    def stop(self, graceful: bool = False, timeout: float = 15.0) -> int | None:
        """Stop the process: at once (SIGTERM then SIGINT: a second signal skips the drain), or with
        ``graceful`` a drain first; SIGKILL if it outlives ``timeout``. Returns the exit status."""
        if self.alive():
            self.terminate()
            if not graceful:
                self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.process.returncode

    def rss_mib(self) -> float:
        """Resident memory of the server process (Linux)."""
        with open(f"/proc/{self.process.pid}/status") as status:
            line = next(line for line in status if line.startswith("VmRSS:"))
        return int(line.split()[1]) / 1024

    def log(self) -> str:
        """The last 4000 characters of the server's log."""
        return self.log_path.read_text(errors="replace")[-4000:]
