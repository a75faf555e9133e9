"""The one place where exceptions become wire errors.

::

    DispatchError                 code (ErrorCode)
    ├── BadRequest                bad_request
    ├── Overloaded                overloaded
    ├── Conflict                  conflict
    ├── Unavailable               unavailable (retryable: try again later)
    ├── NoAnswer                  timeout (no dispatcher answered in time)
    └── Answered                  the code a dispatcher answered with (clients raise it)

``to_error`` maps these (the store's :class:`~dispatcher.store.StoreError` is an
``Unavailable``: the database is down or restarting), the planner's exception
tree, pydantic validation errors and undecodable payloads; anything else
becomes ``internal`` and is logged with its traceback.
"""

from __future__ import annotations

import json
import logging

from pydantic import ValidationError

from dispatcher.protocol import Error, ErrorCode
from planner.errors import PlannerError

__all__ = ["Answered", "BadRequest", "Conflict", "DispatchError", "NoAnswer", "Overloaded",
           "Unavailable", "to_error"]

log = logging.getLogger(__name__)


class DispatchError(Exception):
    """A service-level failure with a wire ``code``."""

    code: ErrorCode = ErrorCode.INTERNAL

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class BadRequest(DispatchError):
    code = ErrorCode.BAD_REQUEST


class Overloaded(DispatchError):
    code = ErrorCode.OVERLOADED


class Conflict(DispatchError):
    code = ErrorCode.CONFLICT


class Unavailable(DispatchError):
    code = ErrorCode.UNAVAILABLE


class NoAnswer(DispatchError):
    code = ErrorCode.TIMEOUT


class Answered(DispatchError):
    """A wire :class:`Error` a dispatcher answered with, raised by a client that asked."""

    def __init__(self, error: Error) -> None:
        super().__init__(error.message, field=error.field)
        self.code = error.code


_PLANNER_CODES: dict[str, ErrorCode] = {
    "bad_request": ErrorCode.BAD_REQUEST,
    "bad_terrain": ErrorCode.BAD_REQUEST,
    "unknown_location": ErrorCode.UNKNOWN_LOCATION,
    "out_of_bounds": ErrorCode.OUT_OF_BOUNDS,
    "start_blocked": ErrorCode.START_BLOCKED,
    "goal_blocked": ErrorCode.GOAL_BLOCKED,
    "unreachable": ErrorCode.UNREACHABLE,
    "budget_exceeded": ErrorCode.TIMEOUT,
}


def to_error(exc: BaseException, *, context: str = "") -> Error:
    """The wire :class:`Error` for ``exc``; unknown ones are logged and become ``internal``."""
    if isinstance(exc, DispatchError):
        if isinstance(exc, Unavailable):
            log.warning("unavailable%s: %s", f" ({context})" if context else "", exc.message)
        return Error(code=exc.code, message=exc.message, field=exc.field)
    if isinstance(exc, PlannerError):
        code = _PLANNER_CODES.get(exc.code)
        if code is not None:
            return Error(code=code, message=exc.message, field=exc.field)
    if isinstance(exc, ValidationError):
        return _validation_error(exc)
    if isinstance(exc, json.JSONDecodeError | UnicodeDecodeError):
        return Error(code=ErrorCode.BAD_REQUEST, message=f"payload is not valid JSON: {exc}")
    log.error("internal error%s", f" ({context})" if context else "", exc_info=exc)
    return Error(code=ErrorCode.INTERNAL,
                 message=f"internal error ({type(exc).__name__}); see the dispatcher log")


def _validation_error(exc: ValidationError) -> Error:
    errors = exc.errors(include_url=False)
    if any(e["type"] == "json_invalid" for e in errors):
        return Error(code=ErrorCode.BAD_REQUEST, message="payload is not valid JSON")
    first = errors[0]
    msg = first["msg"].removeprefix("Value error, ")
    field = ".".join(str(p) for p in first["loc"]) or None
    more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
    where = f"{field}: " if field else ""
    return Error(code=ErrorCode.BAD_REQUEST, message=f"{where}{msg}{more}", field=field)
