"""A loopback TCP proxy for fault tests: forwards to one target, and can cut the link.

:class:`TcpProxy` listens on ``127.0.0.1:port`` and forwards each accepted
connection to ``127.0.0.1:target_port`` (two pump threads a connection).
:meth:`TcpProxy.cut` closes every connection (both sides see the link drop at
once) and, until :meth:`TcpProxy.restore`, refuses new ones: they are accepted
and closed at once, before a byte is forwarded, as a peer behind a broken link
would look to a client retrying its connect. Threads and sockets only, 127.0.0.1
only.
"""

from __future__ import annotations

import contextlib
import socket
import threading

__all__ = ["TcpProxy"]

_CHUNK = 65536


class TcpProxy:
    """Forward ``127.0.0.1:port`` to ``127.0.0.1:target_port``; :meth:`cut` / :meth:`restore`.

    Use as a context manager (or :meth:`start` / :meth:`close`). ``port`` 0 picks a
    free one, read back from :attr:`port` once started. :attr:`refused` counts the
    connections refused while cut.
    """

    def __init__(self, target_port: int, port: int = 0) -> None:
        self.target_port = target_port
        self.port = port
        self.refused = 0
        self._lock = threading.Lock()
        self._cut = False
        self._closed = False
        self._conns: set[socket.socket] = set()
        self._listener: socket.socket | None = None
        self._acceptor: threading.Thread | None = None

    def __enter__(self) -> TcpProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def endpoint(self) -> str:
        """The proxy's Zenoh endpoint, ``tcp/127.0.0.1:port``."""
        return f"tcp/127.0.0.1:{self.port}"

    def start(self) -> TcpProxy:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self.port = listener.getsockname()[1]
        self._listener = listener
        self._acceptor = threading.Thread(target=self._accept, name="proxy-accept", daemon=True)
        self._acceptor.start()
        return self

    def cut(self) -> int:
        """Drop every connection and refuse new ones until :meth:`restore`; the number dropped."""
        with self._lock:
            self._cut = True
            conns, self._conns = self._conns, set()
        for s in conns:
            _kill(s)
        return len(conns) // 2

    def restore(self) -> None:
        """Accept and forward new connections again."""
        with self._lock:
            self._cut = False

    @property
    def connections(self) -> int:
        """Connections being forwarded now."""
        with self._lock:
            return len(self._conns) // 2

    def close(self) -> None:
        with self._lock:
            self._closed = True
        if self._listener is not None:
            _kill(self._listener)
        self.cut()
        if self._acceptor is not None:
            self._acceptor.join(timeout=5.0)

    def _accept(self) -> None:
        assert self._listener is not None
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return  # closed
            with self._lock:
                if self._closed:
                    _kill(client)
                    return
                refuse = self._cut
                if refuse:
                    self.refused += 1
            if refuse:
                _kill(client)
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=10)
            except OSError:
                _kill(client)
                continue
            upstream.settimeout(None)
            with self._lock:
                if self._cut or self._closed:  # cut while connecting upstream
                    _kill(client)
                    _kill(upstream)
                    continue
                self._conns.update((client, upstream))
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(src, dst), name="proxy-pump",
                                 daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(_CHUNK):
                dst.sendall(data)
        except OSError:
            pass
        finally:  # one side ended: end both
            with self._lock:
                self._conns.discard(src)
                self._conns.discard(dst)
            _kill(src)
            _kill(dst)


def _kill(s: socket.socket) -> None:
    """Shut down and close (shutdown wakes a thread blocked in recv on it)."""
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        s.close()
