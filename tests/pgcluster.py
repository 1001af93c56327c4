"""A throwaway PostgreSQL cluster for the tests: `initdb` in a temporary folder, `pg_ctl start` on a free port of
127.0.0.1 (no Unix socket), trust authentication for the local superuser `geoloc`, stopped and removed at the end.

initdb and postgres refuse to run as root; as root (CI) the cluster belongs to, and runs as, the unprivileged user
`nobody` (via runuser), in a folder of its own under /tmp (pytest's own temporary folders are closed to others).
Debian puts the server binaries in /usr/lib/postgresql/VERSION/bin (the newest is used; $GEOLOC_PG_BIN overrides).
A normal module (not conftest.py) so that tests and benchmarks import it by name.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

import psycopg

RUN_AS = "nobody"


def pg_bin() -> Path:
    if os.environ.get("GEOLOC_PG_BIN"):
        return Path(os.environ["GEOLOC_PG_BIN"])
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parent.parent.name))
    if found:
        return Path(found[-1]).parent
    w = shutil.which("initdb")
    if w:
        return Path(w).parent
    raise RuntimeError("no PostgreSQL server binaries (initdb): install Debian's postgresql (.ci/run does)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """One running cluster: `url(dbname)`, `new_database()`, `stop()` / `start()` (a restart under clients),
    `close()` (stop and remove)."""

    def __init__(self):
        self.bin = pg_bin()
        self.root = os.geteuid() == 0
        self.dir = Path(tempfile.mkdtemp(prefix="geoloc-pg-"))
        self.data = self.dir / "data"
        self.log = self.dir / "server.log"
        self.port = free_port()
        if self.root:
            pw = pwd.getpwnam(RUN_AS)
            os.chown(self.dir, pw.pw_uid, pw.pw_gid)
        self._run([str(self.bin / "initdb"), "-D", str(self.data), "-U", "geoloc", "--auth=trust", "-E", "UTF8",
                   "--locale=C", "-N"])
        conf = self.data / "postgresql.conf"
        with open(conf, "a", encoding="utf-8") as f:  # as root: the file is nobody's, root may still append
            f.write(f"\nport = {self.port}\nlisten_addresses = '127.0.0.1'\nunix_socket_directories = ''\n"
                    "max_connections = 200\nfsync = on\nsynchronous_commit = on\n")
        self.start()
        self.databases: list[str] = []
        self._template: str | None = None

    def _run(self, cmd: list[str], check: bool = True) -> subprocess.CompletedProcess:
        if self.root:
            cmd = ["runuser", "-u", RUN_AS, "--", *cmd]
        return subprocess.run(cmd, capture_output=True, text=True, check=check, cwd=self.dir)

    def url(self, dbname: str = "postgres", **options) -> str:
        q = "&".join(f"{k}={v}" for k, v in options.items())
        return f"postgresql://geoloc@127.0.0.1:{self.port}/{dbname}" + (f"?{q}" if q else "")

    def start(self) -> None:
        r = self._run([str(self.bin / "pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60",
                       "start"], check=False)
        if r.returncode != 0:
            raise RuntimeError(f"pg_ctl start failed: {r.stdout}{r.stderr}\n{self.server_log()}")
        end = time.monotonic() + 30
        while True:
            try:
                psycopg.connect(self.url(), connect_timeout=2).close()
                return
            except psycopg.OperationalError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)

    def stop(self, mode: str = "fast") -> None:
        self._run([str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop"],
                  check=False)

    def server_log(self) -> str:
        try:
            return self.log.read_text(encoding="utf-8", errors="replace")[-4000:]
        except OSError:
            return ""

    def new_database(self) -> str:
        """A fresh database (PostGIS in it when the server has it: copied from a template made once, since
        CREATE EXTENSION postgis takes a second or two); its URL."""
        name = "t_" + uuid.uuid4().hex[:12]
        with psycopg.connect(self.url(), autocommit=True) as c:
            if self._template is None:
                self._template = "template1"
                if c.execute("SELECT 1 FROM pg_available_extensions WHERE name = 'postgis'").fetchone():
                    c.execute("CREATE DATABASE geoloc_template")
                    with psycopg.connect(self.url("geoloc_template"), autocommit=True) as t:
                        t.execute("CREATE EXTENSION postgis")
                    self._template = "geoloc_template"
            c.execute(f"CREATE DATABASE {name} TEMPLATE {self._template}")
        self.databases.append(name)
        return self.url(name)

    def new_session_url(self) -> str:
        """A fresh schema in one shared database (PostGIS in `public`), as a URL whose search_path is that schema:
        how one database holds several sessions, and much cheaper than a database per test."""
        if "geoloc_sessions" not in self.databases:
            url = self.new_database()
            with psycopg.connect(self.url(), autocommit=True) as c:
                c.execute(f"ALTER DATABASE {url.rsplit('/', 1)[1]} RENAME TO geoloc_sessions")
            self.databases[-1] = "geoloc_sessions"
        name = "s_" + uuid.uuid4().hex[:12]
        with psycopg.connect(self.url("geoloc_sessions"), autocommit=True) as c:
            c.execute(f"CREATE SCHEMA {name}")
        return self.url("geoloc_sessions", options=f"-csearch_path%3D{name}%2Cpublic")

    def has_postgis(self) -> bool:
        with psycopg.connect(self.url(), autocommit=True) as c:
            return c.execute("SELECT 1 FROM pg_available_extensions WHERE name = 'postgis'").fetchone() is not None

    def close(self) -> None:
        self.stop("immediate")
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
