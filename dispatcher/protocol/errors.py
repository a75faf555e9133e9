"""Wire error codes and the Error message: the one vocabulary every reply and status uses."""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Error", "ErrorCode"]


class ErrorCode(StrEnum):
    """Stable error codes on the wire (``Error.code``)."""

    BAD_REQUEST = "bad_request"
    UNKNOWN_LOCATION = "unknown_location"
    UNKNOWN_TASK = "unknown_task"
    OUT_OF_BOUNDS = "out_of_bounds"
    START_BLOCKED = "start_blocked"
    GOAL_BLOCKED = "goal_blocked"
    UNREACHABLE = "unreachable"
    OVERLOADED = "overloaded"
    TIMEOUT = "timeout"
    UNAVAILABLE = "unavailable"
    CONFLICT = "conflict"
    CANCELLED = "cancelled"
    UNAUTHORIZED = "unauthorized"
    FORBIDDEN = "forbidden"
    NOT_FOUND = "not_found"
    INTERNAL = "internal"


class Error(BaseModel):
    """A failure a person can act on: ``code``, ``message`` and, where known, the ``field``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    code: ErrorCode
    message: str = Field(min_length=1, max_length=2000)
    field: str | None = None
