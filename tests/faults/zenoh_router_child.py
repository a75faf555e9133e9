"""A Zenoh router in a child process of its own, so a test can kill it with SIGKILL.

``pitdispatch serve`` embeds a router unless it is given ``--connect``; to cut the
router away from a dispatcher, the router must be another process. Run as a
script (``python zenoh_router_child.py ENDPOINT``), it opens a router-mode
:class:`~dispatcher.transport.zenoh_bus.ZenohBus` listening only on ``ENDPOINT``,
prints ``router ready on ENDPOINT`` and waits for SIGTERM or SIGINT (then closes
it and exits 0). :class:`RouterChild` starts one and waits for that line.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

__all__ = ["RouterChild"]

READY = "router ready on"


class RouterChild:
    """``python zenoh_router_child.py endpoint`` as a child; stderr goes to ``stderr_path``.

    :meth:`start` starts it and waits (``timeout`` s) for its ready line; a router
    that cannot bind (the port taken) exits 1, and ``start`` raises then.
    """

    def __init__(self, endpoint: str, stderr_path: Path) -> None:
        self.endpoint = endpoint
        self.stderr_path = stderr_path
        self.proc: subprocess.Popen[str] | None = None

    def start(self, timeout: float) -> RouterChild:
        with self.stderr_path.open("ab") as err:
            self.proc = subprocess.Popen([sys.executable, __file__, self.endpoint],
                                         stdout=subprocess.PIPE, stderr=err,
                                         stdin=subprocess.DEVNULL, text=True)
        ready = threading.Event()
        proc = self.proc

        def read() -> None:  # the first line, then the rest is drained (never blocks the child)
            assert proc.stdout is not None
            for line in proc.stdout:
                if READY in line:
                    ready.set()

        threading.Thread(target=read, name="router-stdout", daemon=True).start()
        if not ready.wait(timeout):
            self.kill()
            raise RuntimeError(f"router on {self.endpoint} not ready in {timeout:g} s: "
                               f"{self.stderr_path.read_text(errors='replace')[-2000:]}")
        return self

    def kill(self) -> int | None:
        """SIGKILL, and the exit status (-9), or None if it was not running."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.kill()
        return self.proc.wait(timeout=30)

    def stop(self) -> int | None:
        """SIGTERM (a clean close), SIGKILL after 20 s; the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait(timeout=30)


def main(endpoint: str) -> int:
    from dispatcher.transport.zenoh_bus import ZenohBus, router_config

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        bus = ZenohBus(router_config([endpoint]))
    except ConnectionError as exc:
        print(f"router on {endpoint} failed: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"{READY} {endpoint}", flush=True)
        while not stop.wait(1.0):  # a timeout, so the signal handler gets to run
            pass
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
