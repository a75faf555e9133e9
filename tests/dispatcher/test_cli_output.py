"""The CLI's one error map (``dispatcher.cli.output``): exception -> ErrorCode, and its line."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from dispatcher.cli.output import error_of, fail
from dispatcher.errors import BadRequest, Overloaded
from dispatcher.protocol import ErrorCode
from dispatcher.settings import ServiceSettings, SettingsFileError
from dispatcher.site import SiteError
from fleet_sim.model import DispatcherTimeout
from planner.errors import (
    BudgetExceeded,
    InvalidOptions,
    OutOfBounds,
    TerrainError,
    UnknownLocation,
    Unreachable,
)


def validation_error() -> ValidationError:
    with pytest.raises(ValidationError) as info:
        ServiceSettings(workers=-1)
    return info.value


@pytest.mark.parametrize(("exc", "code"), [
    (UnknownLocation("unknown location 'x'"), ErrorCode.UNKNOWN_LOCATION),
    (OutOfBounds("off the map"), ErrorCode.OUT_OF_BOUNDS),
    (Unreachable("no route"), ErrorCode.UNREACHABLE),
    (InvalidOptions("alpha must be in [0, 1]"), ErrorCode.BAD_REQUEST),  # a ValueError too
    (TerrainError("pit.npz: not a terrain"), ErrorCode.BAD_REQUEST),
    (BudgetExceeded("search budget spent", reason="time", nodes_expanded=9), ErrorCode.TIMEOUT),
    (BadRequest("--hours must be > 0"), ErrorCode.BAD_REQUEST),
    (Overloaded("256 plans in flight"), ErrorCode.OVERLOADED),
    (SiteError("site.toml: [truck] power_w: must be a number"), ErrorCode.BAD_REQUEST),
    (SettingsFileError("s.toml: unknown key 'wrokers'"), ErrorCode.BAD_REQUEST),
    (ValueError("bad [shift] table"), ErrorCode.BAD_REQUEST),
    (ConnectionError("cannot reach the Zenoh router"), ErrorCode.UNAVAILABLE),
    (TimeoutError("no dispatcher alive within 10 s"), ErrorCode.TIMEOUT),
    (DispatcherTimeout("the dispatcher stopped answering"), ErrorCode.TIMEOUT),
])
def test_each_failure_has_one_code(exc: Exception, code: ErrorCode) -> None:
    got, message = error_of(exc)
    assert got is code
    assert message and "\n" not in message


def test_a_validation_error_names_its_field_on_one_line() -> None:
    code, message = error_of(validation_error())
    assert code is ErrorCode.BAD_REQUEST
    assert message.startswith("workers: ") and "\n" not in message


def test_an_unknown_exception_is_internal_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    code, message = error_of(RuntimeError("a bug"))
    assert code is ErrorCode.INTERNAL
    assert "RuntimeError" in message
    assert any(r.exc_info for r in caplog.records)


def test_fail_prints_one_line_with_the_code_and_returns_1(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert fail(ErrorCode.TIMEOUT, "no dispatcher\n  answered") == 1
    out, err = capsys.readouterr()
    assert out == ""
    assert err == "pitdispatch: error [timeout]: no dispatcher answered\n"


def test_fail_takes_only_error_codes() -> None:
    with pytest.raises(ValueError):
        fail("slow", "not a code")  # type: ignore[arg-type]
