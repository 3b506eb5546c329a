"""Several DrivePI replicas behind nginx with scene affinity, on loopback: the scale-out picture on one machine.

    .venv/bin/python deploy/local/replicas.py                        # 2 replicas, nginx on 127.0.0.1:8080
    .venv/bin/python deploy/local/replicas.py --replicas 3 --port 9000 -- --max-running 8 --no-warmup

Each replica is ``python -m drivepi.service`` on its own loopback port (arguments after ``--`` go to
every replica). nginx (``/usr/sbin/nginx``, Debian's package) runs in the foreground with a config
generated in a temporary folder; it hashes ``$drivepi_scene_id`` — the map in
``deploy/nginx/scene-affinity.conf``, the same file the Kubernetes ingress uses — with
``hash … consistent``, so every request about a scene reaches one replica, and a dead replica's
scenes move to the others (the client re-uploads them on 404). Ctrl-C stops everything.

The test ``tests/deploy/test_replicas.py`` drives :class:`LocalCluster` directly.
"""

from __future__ import annotations

import argparse
import grp
import os
import pwd
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))  # the one server spawner, shared with the tests and the load bench
from support.server import ServerProcess, free_port  # noqa: E402

Replica = ServerProcess  # one replica: its url, address (as nginx names it), kill(), stop(), rss_mib(), log()
AFFINITY_CONF = ROOT / "deploy" / "nginx" / "scene-affinity.conf"
NGINX = "/usr/sbin/nginx"
UPSTREAM_HEADER = "X-DrivePI-Upstream"  # which replica(s) nginx tried, for people and tests


def nginx_config(listen_port: int, upstreams: list[str], workdir: Path) -> str:
    """An nginx.conf for the foreground master: temp paths and logs in ``workdir``, loopback only."""
    user = ""
    if os.geteuid() == 0:  # workers would drop to the compiled-in user, whose group may not exist here
        nobody = pwd.getpwnam("nobody")
        user = f"user nobody {grp.getgrgid(nobody.pw_gid).gr_name};"
    servers = "\n".join(f"        server {address} max_fails=1 fail_timeout=10s;" for address in upstreams)
    temp = "\n".join(f"    {kind}_temp_path {workdir / kind};" for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
    return f"""\
daemon off;
worker_processes 1;
pid {workdir / "nginx.pid"};
error_log {workdir / "error.log"} warn;
{user}
events {{
    worker_connections 512;
}}
http {{
    include {AFFINITY_CONF};
{temp}
    log_format drivepi '$remote_addr "$request" $status scene=$drivepi_scene_id upstream=$upstream_addr $request_time';
    access_log {workdir / "access.log"} drivepi;
    # As the ingress: bodies up to DRIVEPI_MAX_BODY_BYTES, reads longer than DRIVEPI_REQUEST_TIMEOUT_S.
    client_max_body_size 64m;
    client_body_buffer_size 1m;
    upstream drivepi {{
        hash $drivepi_scene_id consistent;
{servers}
    }}
    server {{
        listen 127.0.0.1:{listen_port};
        location / {{
            proxy_pass http://drivepi;
            proxy_http_version 1.1;
            proxy_set_header Host $host;
            proxy_buffering off;
            proxy_read_timeout 75s;
            # A refused connection (a dead replica) moves on to the next replica on the ring; the
            # request body is buffered, so an upload can be sent again.
            proxy_next_upstream error timeout;
            proxy_next_upstream_tries {len(upstreams)};
            add_header {UPSTREAM_HEADER} $upstream_addr always;
        }}
    }}
}}
"""


@dataclass
class LocalCluster:
    """``replicas`` service processes and nginx in front; ``url`` is nginx. Example::

        with LocalCluster(2) as cluster, Client(cluster.url) as client:
            sid = client.upload_scene(scene)
            client.answer(sid, "What is the safe action of the ego car?")
            cluster.replicas[0].kill()
    """

    replicas_wanted: int = 2
    port: int = 0  # nginx's; 0 picks a free one
    serve_args: tuple[str, ...] = ()
    threads: int = 1  # torch threads per replica
    nginx: str = NGINX
    replicas: list[Replica] = field(default_factory=list)
    workdir: Path | None = None
    _nginx: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LocalCluster:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, timeout: float = 120.0) -> LocalCluster:
        if not Path(self.nginx).is_file():
            raise FileNotFoundError(f"{self.nginx} not found: apt-get install nginx (listed in .ci/apt-packages)")
        self.workdir = Path(tempfile.mkdtemp(prefix="drivepi-replicas-"))
        self.workdir.chmod(0o755)  # nginx workers (another user when run as root) write their temp files here
        self.port = self.port or free_port()
        try:
            for _ in range(self.replicas_wanted):
                self.replicas.append(self._start_replica())
            config = self.workdir / "nginx.conf"
            config.write_text(nginx_config(self.port, [r.address for r in self.replicas], self.workdir))
            self._nginx = subprocess.Popen(
                [self.nginx, "-p", str(self.workdir), "-c", str(config), "-e", str(self.workdir / "error.log")],
                stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
            )
            with ThreadPoolExecutor(len(self.replicas)) as pool:
                list(pool.map(lambda replica: self._wait_ready(replica, timeout), self.replicas))
            self._wait_nginx(timeout=10)
        except BaseException:
            self.stop()
            raise
        return self

    def _start_replica(self) -> Replica:
        return ServerProcess(*self.serve_args, threads=self.threads, log_dir=self.workdir, cwd=ROOT)

    def _wait_ready(self, replica: Replica, timeout: float) -> None:
        replica.wait_ready(timeout)

    def _wait_nginx(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._nginx.poll() is not None:
                raise RuntimeError(f"nginx exited with {self._nginx.returncode}:\n{self.nginx_log()}")
            try:
                httpx.get(f"{self.url}/livez", timeout=2)
                return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError(f"nginx not answering on {self.port}:\n{self.nginx_log()}")

    def replica_at(self, address: str) -> Replica:
        """The replica nginx calls ``address`` (the last one tried, for a header listing several)."""
        last = address.split(",")[-1].strip()
        return next(replica for replica in self.replicas if replica.address == last)

    def nginx_log(self) -> str:
        logs = [self.workdir / name for name in ("error.log", "access.log")] if self.workdir else []
        return "\n".join(path.read_text()[-3000:] for path in logs if path.exists())

    def stop(self) -> None:
        if self._nginx is not None and self._nginx.poll() is None:
            self._nginx.send_signal(signal.SIGQUIT)  # graceful: finish requests, then exit
            try:
                self._nginx.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._nginx.kill()
                self._nginx.wait()
        with ThreadPoolExecutor(max(1, len(self.replicas))) as pool:
            list(pool.map(lambda replica: replica.stop(graceful=True, timeout=20), self.replicas))
        if self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replicas", type=int, default=2)
    parser.add_argument("--port", type=int, default=8080, help="nginx's port on 127.0.0.1")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per replica")
    parser.add_argument("serve_args", nargs="*", help="after --: flags for every replica (drivepi serve --help)")
    args = parser.parse_args()
    cluster = LocalCluster(args.replicas, args.port, tuple(args.serve_args), args.threads)
    with cluster:
        print(f"nginx on {cluster.url} → " + ", ".join(f"{r.url} (pid {r.process.pid})" for r in cluster.replicas))
        print(f"logs in {cluster.workdir}; Ctrl-C stops everything", flush=True)
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # stop the children on SIGTERM too
        try:
            while True:  # a replica that dies stays dead, as a crashed pod would until restarted
                time.sleep(1)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
