"""Service settings: defaults, environment, settings files, precedence, the Zenoh config."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from dispatcher.settings import (
    DEFAULT_LISTEN,
    ServiceSettings,
    SettingsFileError,
    build_settings,
    check_endpoint,
    zenoh_config_json,
)


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """No PITDISPATCH_* variable of the machine running the tests leaks in."""
    for name in list(os.environ):
        if name.upper().startswith("PITDISPATCH_"):
            monkeypatch.delenv(name)


def test_defaults() -> None:
    s = ServiceSettings()
    assert (s.prefix, s.site, s.dispatcher_id) == ("mine", "demo", "dispatcher-1")
    assert s.zenoh_mode == "router"
    assert s.listen == list(DEFAULT_LISTEN) == ["tcp/127.0.0.1:7447"]
    assert s.connect == []
    assert ServiceSettings().listen is not s.listen  # no shared mutable default
    assert s.workers == 0  # planning threads, one per core
    assert (s.queue_bound, s.cache_entries, s.max_expansions) == (256, 10_000, None)
    assert (s.plan_timeout_s, s.metrics_interval_s) == (2.0, 1.0)
    assert s.metrics_port is None and s.metrics_addr == "127.0.0.1"
    assert s.settings_file is None
    with pytest.raises(ValidationError):
        s.workers = 3  # frozen


def test_environment_variables(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PITDISPATCH_WORKERS", "0")
    monkeypatch.setenv("PITDISPATCH_SITE", "deploy/sites/demo.toml")
    monkeypatch.setenv("PITDISPATCH_METRICS_PORT", "9108")
    monkeypatch.setenv("pitdispatch_queue_bound", "17")  # case-insensitive
    monkeypatch.setenv("PITDISPATCH_LISTEN", '["tcp/127.0.0.1:7500", "tcp/[::1]:7500"]')
    s = ServiceSettings()
    assert (s.workers, s.site, s.metrics_port, s.queue_bound) == (
        0, "deploy/sites/demo.toml", 9108, 17)
    assert s.listen == ["tcp/127.0.0.1:7500", "tcp/[::1]:7500"]
    assert s.zenoh_mode == "router"


@pytest.mark.parametrize("value", ["tcp/127.0.0.5:7447,tcp/127.0.0.6:7447",
                                   '["tcp/127.0.0.5:7447", "tcp/127.0.0.6:7447"]',
                                   " tcp/127.0.0.5:7447 , tcp/127.0.0.6:7447 "])
def test_connect_from_env_as_list_or_commas(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv("PITDISPATCH_CONNECT", value)
    s = ServiceSettings()
    assert s.connect == ["tcp/127.0.0.5:7447", "tcp/127.0.0.6:7447"]
    assert s.zenoh_mode == "client" and s.listen == []


def test_bad_environment_value(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PITDISPATCH_WORKERS", "-1")
    with pytest.raises(ValidationError, match="workers"):
        ServiceSettings()


def test_toml_and_json_files(tmp_path: Path) -> None:
    toml = tmp_path / "serve.toml"
    toml.write_text('dispatcher_id = "d-7"\nworkers = 2\nconnect = ["tcp/127.0.1.1:7447"]\n'
                    "metrics_port = 9200\n")
    s = ServiceSettings(settings_file=toml)
    assert (s.dispatcher_id, s.workers, s.metrics_port) == ("d-7", 2, 9200)
    assert s.connect == ["tcp/127.0.1.1:7447"] and s.zenoh_mode == "client"
    assert s.settings_file == toml
    js = tmp_path / "serve.json"
    js.write_text(json.dumps({"prefix": "quarry", "cache_entries": 0, "zenoh_mode": "peer",
                              "listen": ["tcp/127.0.0.1:0"]}))
    s = ServiceSettings(settings_file=js)
    assert (s.prefix, s.cache_entries, s.zenoh_mode, s.listen) == (
        "quarry", 0, "peer", ["tcp/127.0.0.1:0"])


def test_precedence_flags_over_env_over_file_over_defaults(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "serve.toml"
    f.write_text("workers = 1\nqueue_bound = 10\ncache_entries = 20\n")
    monkeypatch.setenv("PITDISPATCH_SETTINGS_FILE", str(f))
    monkeypatch.setenv("PITDISPATCH_WORKERS", "2")
    monkeypatch.setenv("PITDISPATCH_QUEUE_BOUND", "30")
    s = build_settings({"workers": 3, "queue_bound": None, "site": None})
    assert s.workers == 3            # flag over env and file
    assert s.queue_bound == 30       # env over file (the flag was not given)
    assert s.cache_entries == 20     # file over default
    assert s.plan_timeout_s == 2.0   # default
    assert s.site == "demo"
    assert s.settings_file == f
    # a settings file given as a flag beats the environment's
    g = tmp_path / "other.json"
    g.write_text('{"cache_entries": 5}')
    assert build_settings(settings_file=g).cache_entries == 5


@pytest.mark.parametrize(("name", "content", "message"), [
    ("s.toml", "workers = 2\nworker = 3\n", "unknown setting 'worker'"),
    ("s.toml", "workers = [", "not valid TOML"),
    ("s.json", "{nope", "not valid JSON"),
    ("s.json", "[1, 2]", "must hold a table"),
    ("s.yaml", "workers: 2", "is .toml or .json"),
    ("s.toml", 'settings_file = "x.toml"\n', "unknown setting 'settings_file'"),
])
def test_bad_settings_files(tmp_path: Path, name: str, content: str, message: str) -> None:
    p = tmp_path / name
    p.write_text(content)
    with pytest.raises(SettingsFileError, match=message) as info:
        ServiceSettings(settings_file=p)
    assert str(info.value).startswith(str(p))
    with pytest.raises(SettingsFileError, match="no such settings file"):
        ServiceSettings(settings_file=tmp_path / "absent.toml")


def test_bad_value_in_file_is_a_validation_error(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('listen = ["http://127.0.0.1:80"]\n')
    with pytest.raises(ValidationError, match="not a Zenoh locator"):
        ServiceSettings(settings_file=p)


def test_zenoh_modes() -> None:
    # connect given: client, and no listen unless asked
    s = ServiceSettings(connect=["tcp/127.0.0.5:7447"])
    assert (s.zenoh_mode, s.listen) == ("client", [])
    # a client cannot listen
    with pytest.raises(ValidationError, match="cannot listen"):
        ServiceSettings(connect=["tcp/127.0.0.5:7447"], listen=["tcp/127.0.0.1:7448"])
    # a client needs a router to connect to
    with pytest.raises(ValidationError, match="needs connect endpoints"):
        ServiceSettings(zenoh_mode="client")
    # a router linked to another router: listens only where asked
    s = ServiceSettings(zenoh_mode="router", connect=["tcp/127.0.0.5:7447"])
    assert (s.zenoh_mode, s.listen) == ("router", [])
    s = ServiceSettings(zenoh_mode="peer", connect=["tcp/127.0.0.5:7447"],
                        listen=["tcp/127.0.0.1:7448"])
    assert (s.zenoh_mode, s.listen) == ("peer", ["tcp/127.0.0.1:7448"])
    with pytest.raises(ValidationError, match="reaches nobody"):
        ServiceSettings(listen=[])
    with pytest.raises(ValidationError):
        ServiceSettings(zenoh_mode="broker")  # type: ignore[arg-type]


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/localhost:7447", "udp/127.0.0.1:7447", "tls/router.mine.local:7447",
    "quic/[::1]:7447", "tcp/[fe80::1%eth0]:7447", "ws/127.0.0.1:8080",
    "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/zenoh.sock"])
def test_good_endpoints(endpoint: str) -> None:
    assert check_endpoint(endpoint, listening=False) == endpoint
    assert ServiceSettings(connect=[endpoint]).connect == [endpoint]


@pytest.mark.parametrize("endpoint", [
    "127.0.0.1:7447", "tcp://127.0.0.1:7447", "http/127.0.0.1:80", "tcp/127.0.0.1",
    "tcp/127.0.0.1:99999", "tcp/:7447", "tcp/bad host:7447", "", "tcp/127.0.0.1:0"])
def test_bad_connect_endpoints(endpoint: str) -> None:
    with pytest.raises(ValidationError):
        ServiceSettings(connect=[endpoint])


def test_listen_port_zero_allowed_but_not_for_connect() -> None:
    assert ServiceSettings(listen=["tcp/127.0.0.1:0"]).listen == ["tcp/127.0.0.1:0"]
    with pytest.raises(ValueError, match="port must be 1-65535"):
        check_endpoint("tcp/127.0.0.1:0", listening=False)
    with pytest.raises(ValidationError, match="listed twice"):
        ServiceSettings(listen=["tcp/127.0.0.1:1", "tcp/127.0.0.1:1"])


@pytest.mark.parametrize(("field", "value"), [
    ("workers", -1), ("queue_bound", 0), ("cache_entries", -1), ("max_expansions", 0),
    ("plan_timeout_s", 0.0), ("plan_timeout_s", float("inf")), ("metrics_port", 70000),
    ("metrics_interval_s", 0), ("dispatcher_id", "d/1"), ("prefix", "mine/*"),
    ("metrics_addr", ""), ("unknown_setting", 1)])
def test_bad_values(field: str, value: Any) -> None:
    with pytest.raises(ValidationError):
        ServiceSettings(**{field: value})


def test_zenoh_config_router_default() -> None:
    cfg = zenoh_config_json(ServiceSettings())
    assert cfg == {"mode": "router", "listen": {"endpoints": ["tcp/127.0.0.1:7447"]},
                   "connect": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}}}
    json.dumps(cfg)  # JSON-able


def test_zenoh_config_client_and_peer() -> None:
    cfg = zenoh_config_json(ServiceSettings(connect=["tcp/127.0.0.5:7447", "tcp/127.0.0.6:7447"]))
    assert cfg["mode"] == "client"
    assert cfg["connect"] == {"endpoints": ["tcp/127.0.0.5:7447", "tcp/127.0.0.6:7447"],
                              "timeout_ms": 60_000}  # a client waits for its router
    assert cfg["listen"] == {"endpoints": []}  # explicit: Zenoh's defaults never apply
    assert cfg["scouting"]["multicast"]["enabled"] is False
    cfg = zenoh_config_json(ServiceSettings(zenoh_mode="peer", listen=["tcp/127.0.0.1:0"]))
    assert (cfg["mode"], cfg["listen"]["endpoints"]) == ("peer", ["tcp/127.0.0.1:0"])
    assert cfg["scouting"] == {"multicast": {"enabled": False}}


def test_zenoh_accepts_the_config() -> None:
    zenoh = pytest.importorskip("zenoh")
    for s in (ServiceSettings(), ServiceSettings(connect=["tcp/127.0.0.1:7447"]),
              ServiceSettings(zenoh_mode="peer", listen=["tcp/127.0.0.1:0"],
                              connect=["tcp/127.0.0.1:7447"])):
        conf = zenoh.Config.from_json5(json.dumps(zenoh_config_json(s)))
        assert json.loads(conf.get_json("mode")) == s.zenoh_mode
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        assert json.loads(conf.get_json("listen/endpoints")) == s.listen
        assert json.loads(conf.get_json("connect/endpoints")) == s.connect


def test_settings_module_builds_nothing_at_import() -> None:
    import dispatcher.settings as mod

    assert not [k for k, v in vars(mod).items() if isinstance(v, ServiceSettings)]
