"""A Zenoh config file under pitdispatch's own settings (``--zenoh-config``).

Real sessions on 127.0.0.1 with explicit ports. The oracle for "the file was
used" is a key from it that changes what the session does (the admin space
answering); TLS from the shipped files is in tests/integration/test_zenoh_mtls.py.
The keys pitdispatch does not own (a client's connect timeout and retry) are
its defaults: a file that sets one keeps its value.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from cli_child import PITDISPATCH
from pydantic import ValidationError

from dispatcher.settings import ServiceSettings
from dispatcher.transport.zenoh_bus import ZenohBus, client_config, router_config


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize(("text", "key"), [
    ('{listen: {endpoints: ["tcp/127.0.0.1:1"]}}', "listen/endpoints"),
    ('{mode: "client"}', "mode"),
    ("{scouting: {multicast: {enabled: true}}}", "scouting/multicast/enabled"),
])
def test_a_file_that_sets_what_pitdispatch_sets_is_refused_naming_the_key(
        tmp_path: Path, free_port: Callable[[], int], text: str, key: str) -> None:
    path = write(tmp_path / "z.json5", text)
    with pytest.raises(ValueError, match=f"sets {key} to .*remove it from the file") as e:
        ZenohBus(router_config([f"tcp/127.0.0.1:{free_port()}"]), base_file=path)
    assert str(path) in str(e.value)


def test_a_file_may_repeat_pitdispatchs_own_values(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = write(tmp_path / "z.json5", json.dumps({
        "mode": "router", "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}}}))
    with ZenohBus(router_config([endpoint]), base_file=path) as router, \
            ZenohBus(client_config([endpoint])) as client:
        router.queryable("f/q", lambda q: q.reply("f/q", b"ok"))
        replies = []
        for _ in range(50):  # until the queryable's declaration has reached the client
            replies = client.get("f/q", b"", timeout_s=1.0)
            if replies:
                break
        assert [r.payload for r in replies] == [b"ok"]


def test_the_files_own_keys_apply(tmp_path: Path, free_port: Callable[[], int]) -> None:
    """``adminspace/enabled`` from the file: the router then answers on ``@/<zid>/router``."""
    path = write(tmp_path / "z.json5", "{adminspace: {enabled: true}}")
    for base_file, answers in ((None, False), (path, True)):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with ZenohBus(router_config([endpoint]), base_file=base_file) as router, \
                ZenohBus(client_config([endpoint])) as client:
            replies = client.get(f"@/{router.zid}/router", b"", timeout_s=2.0)
            assert any(r.ok for r in replies) == answers, replies
            if answers:
                info = json.loads(next(r for r in replies if r.ok).payload)
                assert info["zid"] == router.zid


@pytest.mark.parametrize("text", ["{mode: ", "{bogus_key: 1}"])
def test_a_malformed_file_is_refused_with_its_name_and_no_source_location(
        tmp_path: Path, free_port: Callable[[], int], text: str) -> None:
    path = write(tmp_path / "z.json5", text)
    with pytest.raises(ValueError, match="zenoh config file") as e:
        ZenohBus(client_config([f"tcp/127.0.0.1:{free_port()}"]), base_file=path)
    assert str(path) in str(e.value) and ".rs:" not in str(e.value)


def test_settings_refuse_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match=r"zenoh config file .* does not exist"):
        ServiceSettings(zenoh_config=tmp_path / "nope.json5")


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(PITDISPATCH), *args], capture_output=True, text=True,
                          timeout=120, stdin=subprocess.DEVNULL)


def test_cli_errors_for_a_bad_zenoh_config_are_one_line_exit_1(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    missing = run_cli("serve", "--listen", f"tcp/127.0.0.1:{free_port()}", "--zenoh-config",
                      str(tmp_path / "nope.json5"), "--workers", "0")
    assert missing.returncode == 1, missing.stderr
    assert "does not exist" in missing.stderr and "Traceback" not in missing.stderr

    listening = write(tmp_path / "l.json5", '{listen: {endpoints: ["tcp/127.0.0.1:1"]}}')
    clash = run_cli("serve", "--listen", f"tcp/127.0.0.1:{free_port()}", "--zenoh-config",
                    str(listening), "--workers", "0")
    assert clash.returncode == 1, clash.stderr
    assert "listen/endpoints" in clash.stderr and "Traceback" not in clash.stderr

    embedded = run_cli("sim", "--embedded", "--zenoh-config", str(listening), "--hours", "0.1")
    assert embedded.returncode == 1
    assert "--embedded" in embedded.stderr and "Traceback" not in embedded.stderr

    dash = run_cli("dashboard", "--connect", f"tcp/127.0.0.1:{free_port()}",
                   "--zenoh-config", str(listening), "--port", "0")
    assert dash.returncode == 1
    assert "listen/endpoints" in dash.stderr and "Traceback" not in dash.stderr


# -- the connect wait: pitdispatch's defaults under a file's own keys ------------------------
def test_a_files_connect_timeout_wins_over_the_wait_pitdispatch_asks_for(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    """No router: with the file's ``timeout_ms: 0`` the 60 s asked for do not apply."""
    path = write(tmp_path / "z.json5", "{connect: {timeout_ms: 0}}")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(ConnectionError) as e:
        ZenohBus(client_config([endpoint], connect_timeout_s=60), base_file=path)
    assert time.monotonic() - t0 < 30, "waited although the file says not to"
    assert "none accepted the session" not in str(e.value)
    assert endpoint in str(e.value) and ".rs:" not in str(e.value)


def test_without_a_file_the_client_waits_its_timeout_then_says_so(
        free_port: Callable[[], int]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match="none accepted the session within 1 s") as e:
        ZenohBus(client_config([endpoint], connect_timeout_s=1))
    assert time.monotonic() - t0 >= 0.9
    assert endpoint in str(e.value) and ".rs:" not in str(e.value)


def test_a_files_connect_retry_is_kept_and_a_client_gets_pitdispatchs_otherwise(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    from dispatcher.transport.zenoh_bus import CONNECT_RETRY, _layer_config

    ours = client_config([f"tcp/127.0.0.1:{free_port()}"], connect_timeout_s=5)
    ours["connect"]["retry"] = dict(CONNECT_RETRY)  # what ZenohBus adds to a client's config
    theirs = {"period_init_ms": 250, "period_max_ms": 250, "period_increase_factor": 1.0}
    with_retry = write(tmp_path / "r.json5", json.dumps({"connect": {"retry": theirs}}))
    other = write(tmp_path / "o.json5", "{adminspace: {enabled: true}}")
    assert json.loads(_layer_config(ours, with_retry).get_json("connect/retry")) == theirs
    got = _layer_config(ours, other)  # retry is inserted whole: its fields alone would fail
    assert json.loads(got.get_json("connect/retry")) == CONNECT_RETRY
    assert json.loads(got.get_json("connect/timeout_ms")) == 5000
