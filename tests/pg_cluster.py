"""A throwaway PostgreSQL cluster for tests: initdb in a temporary directory, a free port.

Importable from any test module (tests/ is on ``sys.path`` through its
conftest); ``tests/conftest.py`` wraps it in the session-scoped ``pg_cluster``
fixture. The binaries are found by :func:`find_bindir`. PostgreSQL refuses to
run as root, so as root every command runs as the ``postgres`` user
(``runuser``) on directories that user owns; as anyone else, as that user.

The cluster listens on 127.0.0.1 only (its Unix socket in its own directory),
with ``fsync=off``: a crash of the test machine may lose it, which is fine for
a cluster that is deleted at the end. TCP logins need the superuser's password
(scram-sha-256), so every URL carries one, as a real deployment's would.
"""

from __future__ import annotations

import atexit
import glob
import itertools
import os
import pwd
import re
import secrets
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

__all__ = ["PgCluster", "find_bindir", "missing_reason"]

_BINARIES = ("initdb", "pg_ctl", "postgres")
_START_ATTEMPTS = 5  # another process may take the picked port before the server binds it
_TIMEOUT_S = 60


def find_bindir() -> Path | None:
    """Where initdb, pg_ctl and postgres are: ``$PG_BINDIR`` if set, else ``PATH`` or Debian's.

    Debian's: the newest ``/usr/lib/postgresql/<major>/bin``.
    """
    if os.environ.get("PG_BINDIR"):
        candidates = [os.environ["PG_BINDIR"]]
    else:
        on_path = shutil.which("initdb")
        candidates = [str(Path(on_path).parent)] if on_path else []

        def version(path: str) -> int:
            match = re.search(r"/postgresql/(\d+)/bin$", path)
            return int(match.group(1)) if match else 0

        candidates += sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=version, reverse=True)
    for directory in candidates:
        if all(os.access(Path(directory) / b, os.X_OK) for b in _BINARIES):
            return Path(directory)
    return None


def missing_reason() -> str | None:
    """Why no cluster can be started here, or None."""
    if find_bindir() is None:
        return "no initdb, pg_ctl and postgres found"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root, and there is no postgres user to run the server as"
    return None


class PgCluster:
    """One cluster: :meth:`start` makes and starts it, :meth:`stop` stops and deletes it.

    Parameters
    ----------
    bindir
        The directory with initdb, pg_ctl and postgres (:func:`find_bindir`).

    Notes
    -----
    :meth:`stop` is registered with ``atexit`` once started, so an interpreter that
    exits without calling it still stops the server; calling it twice does nothing.
    """

    user = "pitdispatch"
    """The cluster's superuser (a role name; the server runs as the OS user)."""

    def __init__(self, bindir: Path) -> None:
        self.bindir = bindir
        self.password = secrets.token_urlsafe(16)
        self.port: int | None = None
        self._base: Path | None = None
        self._names = itertools.count(1)

    def __enter__(self) -> PgCluster:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def _data(self) -> Path:
        assert self._base is not None, "the cluster is not started"
        return self._base / "data"

    def start(self) -> None:
        """initdb in a new temporary directory, then start the server on a free port.

        Raises
        ------
        RuntimeError
            initdb or the server failed (the message has their output and log).
        """
        self._base = Path(tempfile.mkdtemp(prefix="pitdispatch-pg-"))
        atexit.register(self.stop)
        sock = self._base / "sock"
        sock.mkdir()
        pwfile = self._base / "pwfile"
        pwfile.write_text(self.password + "\n")
        if os.geteuid() == 0:  # the server's files belong to the user it runs as
            owner = pwd.getpwnam("postgres")
            for path in (self._base, sock, pwfile):
                os.chown(path, owner.pw_uid, owner.pw_gid)
        self._run("initdb", "-D", str(self._data), "-U", self.user, f"--pwfile={pwfile}",
                  "--auth-local=trust", "--auth-host=scram-sha-256", "--encoding=UTF8",
                  "--locale=C", "--no-sync", "--no-instructions")
        pwfile.unlink()
        error: RuntimeError | None = None
        for _ in range(_START_ATTEMPTS):
            port = _pick_free_port()
            try:
                self._run("pg_ctl", "start", "-D", str(self._data), "-w", "-t", str(_TIMEOUT_S),
                          "-l", str(self._base / "server.log"), "-o",
                          f"-p {port} -k {sock} -c listen_addresses=127.0.0.1 -c fsync=off "
                          "-c full_page_writes=off -c max_connections=50")
            except RuntimeError as exc:
                error = exc
                continue
            self.port = port
            return
        raise RuntimeError(f"the PostgreSQL server did not start on {_START_ATTEMPTS} "
                           "ports") from error

    def stop(self) -> None:
        """Stop the server (``pg_ctl stop -m fast``) and delete its directory; idempotent."""
        base, self._base = self._base, None
        if base is None:
            return
        atexit.unregister(self.stop)
        try:
            if self.port is not None and (base / "data" / "postmaster.pid").exists():
                self._run("pg_ctl", "stop", "-D", str(base / "data"), "-m", "fast", "-w",
                          "-t", str(_TIMEOUT_S))
        finally:
            self.port = None
            shutil.rmtree(base, ignore_errors=True)

    def restart(self) -> None:
        """Restart the server on the same port and data (``pg_ctl restart -m fast``).

        Fast mode ends every session at once (their next statement fails with a lost
        connection); it returns once the server accepts connections again.
        """
        assert self._base is not None and self.port is not None, "the cluster is not started"
        self._run("pg_ctl", "restart", "-D", str(self._data), "-m", "fast", "-w",
                  "-t", str(_TIMEOUT_S), "-l", str(self._base / "server.log"))

    def url(self, dbname: str = "postgres") -> str:
        """``postgresql://pitdispatch:PASSWORD@127.0.0.1:PORT/dbname``."""
        assert self.port is not None, "the cluster is not started"
        return f"postgresql://{self.user}:{self.password}@127.0.0.1:{self.port}/{dbname}"

    def create_database(self, name: str | None = None) -> str:
        """``CREATE DATABASE name`` (by default ``t_1``, ``t_2`` ...); returns its URL."""
        import psycopg  # only the tests that use a cluster need it

        name = name or f"t_{next(self._names)}"
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def _run(self, binary: str, *args: str) -> None:
        """Run one of the binaries (as the postgres user when root); RuntimeError if it fails."""
        command = [str(self.bindir / binary), *args]
        if os.geteuid() == 0:
            command = ["runuser", "-u", "postgres", "--", *command]
        done = subprocess.run(command, capture_output=True, text=True, timeout=_TIMEOUT_S * 2,
                              stdin=subprocess.DEVNULL, cwd=tempfile.gettempdir(),
                              env={**os.environ, "LC_ALL": "C"})
        if done.returncode != 0:
            server_log = self._base / "server.log" if self._base is not None else None
            tail = (server_log.read_text(errors="replace")[-4000:]
                    if server_log is not None and server_log.exists() else "")
            raise RuntimeError(f"{binary} {' '.join(args[:2])} failed ({done.returncode}): "
                               f"{done.stdout}{done.stderr}{tail}")


def _pick_free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
