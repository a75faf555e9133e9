"""Service settings for ``pitdispatch serve``: pydantic-settings, built once at the entry point.

Sources, highest precedence first:

1. **flags**: keyword arguments to :class:`ServiceSettings` (the CLI passes the
   flags the user gave; :func:`build_settings` drops the ones left at None);
2. **environment**: ``PITDISPATCH_<FIELD>`` (case-insensitive), e.g.
   ``PITDISPATCH_WORKERS=4``. Endpoint lists take a JSON array or a
   comma-separated string: ``PITDISPATCH_CONNECT=tcp/127.0.0.1:7447,tcp/127.0.0.1:7448``;
3. **settings file**: TOML (``.toml``) or JSON (``.json``) with the same field
   names at the top level, named by ``settings_file`` (a flag) or
   ``PITDISPATCH_SETTINGS_FILE``. Unknown keys are errors;
4. **defaults** below.

No ``.env`` files or secrets directories are read. Nothing here is built at
import time: the CLI builds one :class:`ServiceSettings` and passes it down.

Zenoh mode: ``zenoh_mode`` defaults to ``router`` (``serve`` runs an embedded
router listening on ``listen``). When ``connect`` is given and ``zenoh_mode``
is not, the mode becomes ``client``; with ``connect`` given or in client mode,
``listen`` is empty unless it is given too. A client has connect endpoints and
no listen endpoints.
:func:`zenoh_config_json` turns this into a Zenoh config with multicast
scouting always off; ``zenoh_config`` names a Zenoh config file it is laid
over (TLS, authentication, access control: see ``deploy/zenoh/``).

Errors: a bad value is a ``pydantic.ValidationError`` naming the field; an
unreadable or malformed settings file is a :class:`SettingsFileError`
(a ``ValueError``) naming the file.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    InitSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from dispatcher.protocol import check_id

__all__ = [
    "DEFAULT_LISTEN",
    "ServiceSettings",
    "SettingsFileError",
    "build_settings",
    "check_endpoint",
    "zenoh_config_json",
]

ENV_PREFIX = "PITDISPATCH_"
DEFAULT_LISTEN: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
_ENDPOINT_FIELDS = ("listen", "connect")

_HOST = r"(?:\[[0-9A-Fa-f:.]+(?:%[\w.-]+)?\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252}[A-Za-z0-9])?)"
_NET = re.compile(rf"^(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>{_HOST}):(?P<port>\d{{1,5}})"
                  r"(?P<rest>[?#].*)?$")
_LOCAL = re.compile(r"^(?P<proto>unixsock-stream|unixpipe|vsock|serial)/(?P<addr>[^?#\s]+)"
                    r"(?P<rest>[?#].*)?$")


class SettingsFileError(ValueError):
    """A settings file that cannot be read or holds unknown keys."""


def check_endpoint(endpoint: str, *, listening: bool) -> str:
    """Return ``endpoint`` if it looks like a Zenoh locator, else raise ``ValueError``.

    Accepted: ``tcp|udp|tls|quic|ws/<host>:<port>`` (host a name, an IPv4
    address or ``[IPv6]``; port 1-65535, or 0 for a listener: any free port),
    and ``unixsock-stream|unixpipe|vsock|serial/<address>``; an optional
    ``?config`` or ``#metadata`` suffix is kept.

    >>> check_endpoint("tcp/127.0.0.1:7447", listening=True)
    'tcp/127.0.0.1:7447'
    """
    if not isinstance(endpoint, str):
        raise ValueError(f"an endpoint is a string like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    m = _NET.match(endpoint)
    if m:
        port = int(m["port"])
        if port > 65535 or (port == 0 and not listening):
            raise ValueError(f"endpoint {endpoint!r}: port must be 1-65535"
                             + (" (0 = any free port)" if listening else ""))
        return endpoint
    if _LOCAL.match(endpoint):
        return endpoint
    raise ValueError(f"endpoint {endpoint!r} is not a Zenoh locator: use "
                     f"'tcp/HOST:PORT' (or udp, tls, quic, ws), e.g. 'tcp/127.0.0.1:7447', "
                     f"or 'unixsock-stream/PATH'")


class ServiceSettings(BaseSettings):
    """Everything ``pitdispatch serve`` needs that is not part of the site.

    Frozen; see the module docstring for sources and precedence.
    """

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True,
                                      case_sensitive=False)

    settings_file: Path | None = Field(
        default=None, description="TOML or JSON settings file (flag or PITDISPATCH_SETTINGS_FILE)")
    prefix: str = Field(default="mine", description="first chunk of every key expression")
    site: str = Field(default="demo", description="built-in site name or site .toml path")
    dispatcher_id: str = Field(default="dispatcher-1",
                               description="this dispatcher's id, unique within the site")
    zenoh_mode: Literal["router", "peer", "client"] = Field(
        default="router", description="router = embedded router; client when connect is given")
    listen: list[str] = Field(default_factory=lambda: list(DEFAULT_LISTEN),
                              description="endpoints to listen on")
    connect: list[str] = Field(default_factory=list,
                               description="endpoints (routers) to connect to")
    connect_timeout_s: float = Field(
        default=60.0, ge=0, allow_inf_nan=False,
        description="client mode: how long start waits for a router to accept the session "
                    "(Zenoh connect/timeout_ms; a zenoh_config file that sets it wins); 0 = "
                    "fail at once")
    zenoh_config: Path | None = Field(
        default=None,
        description="Zenoh config file (JSON5/YAML: TLS, auth, access control) under the "
                    "mode and endpoints set here; a relative path is from the working "
                    "directory")
    workers: int = Field(
        default=0, ge=0,
        description="0 = planning threads in this process, one per core (the default: the "
                    "lowest latency); N = N worker processes on a shared-memory terrain, "
                    "for crash isolation")
    data_dir: Path = Field(
        default=Path("var"),
        description="where the task store lives (pitdispatch.sqlite3); a relative path is "
                    "from the working directory")
    store: str | None = Field(
        default=None,
        description="task store URL instead of data_dir: sqlite:///PATH or "
                    "postgresql://USER@HOST[:PORT]/DB")
    queue_bound: int = Field(default=256, ge=1, description="plans in flight before 'overloaded'")
    cache_entries: int = Field(default=10_000, ge=0, description="route cache size; 0 = off")
    cache_mb: float = Field(default=256.0, gt=0, allow_inf_nan=False,
                            description="route cache memory cap, MB (estimated per route)")
    finished_tasks_kept: int = Field(
        default=1000, ge=0,
        description="finished tasks kept in memory; older ones are answered from the store")
    max_expansions: int | None = Field(
        default=None, ge=1,
        description="cap on request budgets; None = the site's budget is the only limit")
    plan_timeout_s: float = Field(default=2.0, gt=0, allow_inf_nan=False,
                                  description="cap on any search's time budget")
    progress_deadline_s: float = Field(
        default=120.0, gt=0, allow_inf_nan=False,
        description="a task whose truck is online and on its way but has neither moved nor "
                    "changed status this long gets its leg planned again from the truck; the "
                    "second time it is taken off the truck (unnamed: another truck; named: "
                    "failed 'timeout')")
    truck_silence_s: float = Field(
        default=30.0, gt=0, allow_inf_nan=False,
        description="a task whose truck has been offline this long is taken off it: an "
                    "unnamed one goes to another truck, a named one fails")
    lease_ttl_s: float = Field(
        default=5.0, ge=0.5, le=600, allow_inf_nan=False,
        description="with a store: how long a dispatcher's leases (its membership, its "
                    "trucks) last unrenewed; survivors take over a dead one's trucks and open "
                    "tasks after it (renewed every ttl / 4)")
    request_timeout_s: float = Field(
        default=10.0, gt=0, allow_inf_nan=False,
        description="a route request still queued this long (or past its own timeout_s) is "
                    "answered 'timeout' without a search")
    metrics_port: int | None = Field(default=None, ge=0, le=65535,
                                     description="HTTP /metrics port; None = no HTTP server")
    metrics_addr: str = Field(default="127.0.0.1", min_length=1,
                              description="HTTP /metrics address")
    metrics_interval_s: float = Field(default=1.0, gt=0, allow_inf_nan=False,
                                      description="seconds between Metrics messages")

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        env = _EnvSource(settings_cls)
        path: str | os.PathLike[str] | None = None
        if isinstance(init_settings, InitSettingsSource):
            path = init_settings.init_kwargs.get("settings_file")
        if path is None:
            path = env.env_vars.get(f"{ENV_PREFIX}settings_file".lower()) or None
        sources: list[PydanticBaseSettingsSource] = [init_settings, env]
        if path is not None:
            sources.append(_FileSource(settings_cls, Path(path)))
        return tuple(sources)

    @model_validator(mode="before")
    @classmethod
    def _client_when_connecting(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        if data.get("connect") or data.get("zenoh_mode") == "client":
            data = dict(data)
            data.setdefault("zenoh_mode", "client")
            data.setdefault("listen", [])
        return data

    @field_validator("listen", "connect", mode="before")
    @classmethod
    def _split(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [p.strip() for p in v.split(",") if p.strip()]
        return v

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str], info: ValidationInfo) -> list[str]:
        for e in v:
            check_endpoint(e, listening=info.field_name == "listen")
        if len(set(v)) != len(v):
            raise ValueError(f"endpoint listed twice in {list(v)}")
        return v

    @field_validator("zenoh_config")
    @classmethod
    def _readable(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"zenoh config file {v} does not exist (or is not a file)")
        return v

    @field_validator("prefix", "dispatcher_id")
    @classmethod
    def _ids(cls, v: str, info: ValidationInfo) -> str:
        return check_id(v, str(info.field_name))

    @model_validator(mode="after")
    def _mode_fits_endpoints(self) -> ServiceSettings:
        if self.zenoh_mode == "client":
            if self.listen:
                raise ValueError("zenoh_mode 'client' cannot listen; drop listen, or use "
                                 "zenoh_mode 'peer' or 'router'")
            if not self.connect:
                raise ValueError("zenoh_mode 'client' needs connect endpoints (scouting is "
                                 "off), e.g. connect = ['tcp/127.0.0.1:7447']")
        elif not self.listen and not self.connect:
            raise ValueError(f"zenoh_mode {self.zenoh_mode!r} with neither listen nor connect "
                             f"endpoints reaches nobody")
        return self


def build_settings(flags: Mapping[str, Any] | None = None, *,
                   settings_file: str | os.PathLike[str] | None = None) -> ServiceSettings:
    """:class:`ServiceSettings` from command-line ``flags``; entries that are None are dropped.

    So a flag the user did not give does not hide the environment or the file.
    """
    given = {k: v for k, v in (flags or {}).items() if v is not None}
    if settings_file is not None:
        given["settings_file"] = Path(os.fspath(settings_file))
    return ServiceSettings(**given)


def zenoh_config_json(settings: ServiceSettings) -> dict[str, Any]:
    """The Zenoh session config of ``settings`` as a JSON-able dict (no zenoh import).

    Always sets the listen and connect endpoints explicitly (so Zenoh's own
    defaults, which listen on all interfaces, never apply) and turns multicast
    scouting off; a client waits ``connect_timeout_s`` for its router. Use it as
    ``zenoh.Config.from_json5(json.dumps(d))``.

    >>> d = zenoh_config_json(ServiceSettings(connect=["tcp/127.0.0.1:7447"], workers=0))
    >>> d["mode"], d["connect"], d["scouting"]["multicast"]
    ('client', {'endpoints': ['tcp/127.0.0.1:7447'], 'timeout_ms': 60000}, {'enabled': False})
    """
    connect: dict[str, Any] = {"endpoints": list(settings.connect)}
    if settings.zenoh_mode == "client":
        connect["timeout_ms"] = math.ceil(settings.connect_timeout_s * 1000)
    return {
        "mode": settings.zenoh_mode,
        "listen": {"endpoints": list(settings.listen)},
        "connect": connect,
        "scouting": {"multicast": {"enabled": False}},
    }


# -- sources ---------------------------------------------------------------------------------
class _EnvSource(EnvSettingsSource):
    """The environment, with endpoint lists also accepted as ``a,b`` (not only JSON)."""

    def decode_complex_value(self, field_name: str, field: FieldInfo, value: Any) -> Any:
        if (field_name in _ENDPOINT_FIELDS and isinstance(value, str)
                and not value.lstrip().startswith("[")):
            return value  # ServiceSettings._split makes the list
        return super().decode_complex_value(field_name, field, value)


class _FileSource(InitSettingsSource):
    """A TOML or JSON settings file; below the environment."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path) -> None:
        data = _read_settings_file(path)
        known = set(settings_cls.model_fields) - {"settings_file"}
        unknown = sorted(k for k in data if k.lower() not in known)
        if unknown:
            raise SettingsFileError(f"{path}: unknown setting {unknown[0]!r}; known: "
                                    f"{', '.join(sorted(known))}")
        super().__init__(settings_cls, {k.lower(): v for k, v in data.items()})


def _read_settings_file(path: Path) -> dict[str, Any]:
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".json"):
        raise SettingsFileError(f"{path}: a settings file is .toml or .json")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SettingsFileError(f"{path}: no such settings file") from None
    except OSError as exc:
        raise SettingsFileError(f"{path}: cannot be read: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8")
        data = tomllib.loads(text) if suffix == ".toml" else json.loads(text)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise SettingsFileError(f"{path}: not valid {suffix[1:].upper()}: {exc}") from exc
    if not isinstance(data, dict):
        raise SettingsFileError(f"{path}: must hold a table (object) of settings")
    return data
