"""The CLI's edge to the terminal: what it prints, its logging, and its one error map.

The CLI writes to stdout and stderr only through the functions here
(:func:`out`, :func:`emit_json`, :func:`note`, :func:`fail`, and logging through the handler
of :func:`setup_logging`); argparse's usage and help and the sim's progress
bar are the only other writers. An error is one stderr line,
``pitdispatch: error [<code>]: <message>``, whose code is always a
:class:`dispatcher.protocol.ErrorCode`, the same vocabulary as the
dispatcher's wire errors; :func:`error_of` maps an exception to that code::

    PlannerError, DispatchError,          as dispatcher.errors.to_error (a bad terrain
    pydantic ValidationError              is bad_request, a spent search budget timeout)
    TimeoutError, DispatcherTimeout       timeout (fleet_sim: no dispatcher answered)
    ConnectionError                       unavailable
    ValueError (SiteError,                bad_request
      SettingsFileError, bad arguments),
    dispatcher.store.StoreError
    anything else                         internal, logged with its traceback

One rule for ``ConnectionError``: it is always ``unavailable``, whether no Zenoh
router accepted the session within ``--connect-timeout`` or a port to listen on
(Zenoh's, ``--metrics-port``, the dashboard's ``--port``) is in use. Each is a
resource outside the command that is not there or is taken right now: the
same command can succeed later, once the router is up or the port is free,
which a ``bad_request`` (fix the arguments or files) never does. A Zenoh
config file zenoh refuses is a ``ValueError``: ``bad_request``.
"""

from __future__ import annotations

import json
import logging
import sys

from dispatcher.errors import DispatchError, to_error
from dispatcher.protocol import ErrorCode
from planner.errors import PlannerError

__all__ = ["PROG", "emit_json", "error_of", "fail", "fmt_eta", "note", "one_line", "out",
           "setup_logging"]

PROG = "pitdispatch"


def out(text: str = "") -> None:
    """One line of the command's output on stdout, flushed (a pipe sees it at once)."""
    print(text, flush=True)


def emit_json(obj: object) -> None:
    """``obj`` as one line of strict JSON (no NaN or Infinity) on stdout."""
    print(json.dumps(obj, allow_nan=False), flush=True)


def note(text: str) -> None:
    """One line about the run, not its result, on stderr (stdout stays the results)."""
    print(f"{PROG}: {one_line(text)}", file=sys.stderr, flush=True)


def fail(code: ErrorCode, text: str) -> int:
    """Print ``pitdispatch: error [<code>]: <text>`` (one line) on stderr; return 1.

    Parameters
    ----------
    code
        The error's code; an :class:`~dispatcher.protocol.ErrorCode` member, never a
        string made up on the spot.
    text
        What went wrong and what to do; folded onto one line.

    Returns
    -------
    int
        1, the exit status of a failed command.
    """
    print(f"{PROG}: error [{ErrorCode(code).value}]: {one_line(text)}", file=sys.stderr,
          flush=True)
    return 1


def error_of(exc: BaseException) -> tuple[ErrorCode, str]:
    """The code and one-line message :func:`fail` prints for ``exc`` (table above).

    Notes
    -----
    ``pydantic.ValidationError`` and ``planner.errors.InvalidOptions`` are
    ``ValueError`` s too; they go through :func:`dispatcher.errors.to_error`
    first, which names the field. An exception no row matches is a bug:
    ``to_error`` logs it with its traceback and it becomes ``internal``.
    """
    from pydantic import ValidationError

    from dispatcher.store import StoreError
    from fleet_sim.model import DispatcherTimeout  # only on the way out: not a cost of plan

    if isinstance(exc, StoreError):  # at start: the configured store is not usable
        return ErrorCode.BAD_REQUEST, one_line(str(exc) or type(exc).__name__)
    if isinstance(exc, DispatchError | PlannerError | ValidationError):
        err = to_error(exc)
        return err.code, one_line(err.message)
    if isinstance(exc, TimeoutError | DispatcherTimeout):
        return ErrorCode.TIMEOUT, one_line(str(exc) or "timed out")
    if isinstance(exc, ConnectionError):
        return ErrorCode.UNAVAILABLE, one_line(str(exc) or type(exc).__name__)
    if isinstance(exc, ValueError):
        return ErrorCode.BAD_REQUEST, one_line(str(exc) or type(exc).__name__)
    err = to_error(exc, context="pitdispatch")
    return err.code, one_line(err.message)


def one_line(text: object) -> str:
    """``str(text)`` with every run of whitespace, newlines included, made one space."""
    return " ".join(str(text).split())


def fmt_eta(seconds: float | None) -> str:
    """``m:ss`` for a duration in seconds, ``-`` for None (no route).

    >>> fmt_eta(125.4), fmt_eta(None)
    ('2:05', '-')
    """
    if seconds is None:
        return "-"
    m, s = divmod(round(seconds), 60)
    return f"{m}:{s:02d}"


class _StderrHandler(logging.Handler):
    """Log records to whatever ``sys.stderr`` is at the time (safe under test capture)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # logging's own contract: report, never raise
            self.handleError(record)


def setup_logging(verbose: int) -> None:
    """Log INFO (``verbose`` 1) or DEBUG (2 or more) to stderr; 0 leaves logging as it is.

    At 0, :data:`logging.lastResort` still prints warnings and errors. Calling
    this twice adds one handler, not two.
    """
    if verbose <= 0:
        return
    root = logging.getLogger()
    if not any(isinstance(h, _StderrHandler) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose > 1 else logging.INFO)
