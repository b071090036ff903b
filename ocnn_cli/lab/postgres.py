"""Throwaway PostgreSQL servers with pgvector for the tests and `benchmarks/fleet.py`: the
`pgserver` package's bundled binaries (initdb, pg_ctl, pg_basebackup; a dev dependency), a
data folder in a temporary directory, listening on 127.0.0.1 at an ephemeral port. As root
(CI) the server runs as pgserver's unprivileged user `pgserver`, as Postgres requires; as
anyone else, as that user.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import psycopg

PASSWORD_ROLE = "ocnn_pw"  # a role that logs in with a password (the secrets tests)
PASSWORD = "s3cret-Pa55word"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_as() -> str | None:
    if os.geteuid() != 0:
        return None
    from pgserver.utils import ensure_user_exists

    ensure_user_exists("pgserver")
    return "pgserver"


def _bin(name: str) -> str:
    from pgserver._commands import POSTGRES_BIN_PATH

    return str(POSTGRES_BIN_PATH / name)


class Cluster:
    """One Postgres server: ``start()``, ``stop()``, ``uri(...)``."""

    def __init__(self, data: Path, port: int | None = None) -> None:
        self.data = data
        self.port = port or free_port()
        self.user = _run_as()
        if self.user is not None:
            from pgserver._commands import POSTGRES_BIN_PATH
            from pgserver.utils import ensure_folder_permissions, ensure_prefix_permissions

            ensure_prefix_permissions(data.parent)
            ensure_prefix_permissions(POSTGRES_BIN_PATH)
            ensure_folder_permissions(POSTGRES_BIN_PATH, 0o055)
            ensure_folder_permissions(POSTGRES_BIN_PATH.parent / "lib", 0o044)
            data.parent.chmod(data.parent.stat().st_mode | 0o777)

    def _run(self, *args: str, timeout: float = 60) -> None:
        done = subprocess.run(args, user=self.user, timeout=timeout, capture_output=True,
                              text=True, cwd=self.data.parent)
        if done.returncode:
            raise RuntimeError(f"{Path(args[0]).name} failed ({done.returncode}): "
                               f"{(done.stderr or done.stdout).strip()[-2000:]}")

    def init(self) -> Cluster:
        """A new data folder: trust on 127.0.0.1 except `PASSWORD_ROLE`, which needs its
        password; replication allowed (for `standby`)."""
        self._run(_bin("initdb"), "-D", str(self.data), "-U", "postgres", "--auth=trust",
                  "--encoding=utf8", "--no-sync")
        (self.data / "pg_hba.conf").write_text(
            f"host all {PASSWORD_ROLE} 127.0.0.1/32 scram-sha-256\n"
            "host all all 127.0.0.1/32 trust\n"
            "host replication all 127.0.0.1/32 trust\n")
        return self

    def standby(self, data: Path) -> Cluster:
        """A streaming hot standby of this server (pg_basebackup -R), not started."""
        replica = Cluster(data)
        self._run(_bin("pg_basebackup"), "-h", "127.0.0.1", "-p", str(self.port), "-U",
                  "postgres", "-D", str(data), "-R", "-X", "stream", "-c", "fast", "--no-sync")
        return replica

    def start(self) -> Cluster:
        options = f"-h 127.0.0.1 -p {self.port} -k '' -c fsync=off"
        self._run(_bin("pg_ctl"), "-D", str(self.data), "-w", "-t", "30", "-o", options,
                  "-l", str(self.data / "server.log"), "start")
        return self

    def stop(self) -> None:
        self._run(_bin("pg_ctl"), "-D", str(self.data), "-w", "-m", "fast", "stop")

    def uri(self, database: str = "postgres", user: str = "postgres", **params: str) -> str:
        query = "&".join(f"{k}={v}" for k, v in params.items())
        return (f"postgresql://{user}@127.0.0.1:{self.port}/{database}"
                + (f"?{query}" if query else ""))

    def execute(self, sql: str, database: str = "postgres") -> list[tuple]:
        with psycopg.connect(self.uri(database), autocommit=True) as conn:
            cur = conn.execute(sql)
            return cur.fetchall() if cur.description else []

    def new_database(self, name: str) -> str:
        """An empty database ``name`` with pgvector; its URI (no map)."""
        self.execute(f'create database "{name}"')
        self.execute("create extension if not exists vector", name)
        return self.uri(name)


@contextmanager
def throwaway(prefix: str = "ocnn-pg-") -> Iterator[Cluster]:
    """A new server in a temporary directory of its own (not under pytest's, which another
    pytest run as the same user may clean up), stopped and deleted at the end."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        cluster = Cluster(Path(tmp) / "primary").init().start()
        try:
            yield cluster
        finally:
            cluster.stop()


def wait_for(check, timeout: float = 20.0, every: float = 0.05) -> bool:
    """Poll ``check()`` until it is true, at most ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(every)
    return bool(check())
