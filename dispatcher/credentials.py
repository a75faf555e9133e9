"""Who may use the HTTP API: a credentials file of users (password login) and API tokens.

A TOML file, one entry per person or system, each with a role::

    [[users]]                       # a person: logs in with name and password
    name = "alice"
    role = "operator"               # viewer (reads) or operator (reads and acts)
    password = "scrypt$16384$8$1$<salt hex>$<hash hex>"

    [[tokens]]                      # a system: sends "Authorization: Bearer <token>"
    name = "mes"
    role = "viewer"
    sha256 = "<hex SHA-256 of the token>"

Neither a password nor a token is stored: ``pitdispatch credentials user``
and ``pitdispatch credentials token`` print entries (:func:`password_entry`,
:func:`new_token`). Passwords are hashed with scrypt (``hashlib.scrypt``, a
salt per user) and checked in constant time; tokens are long random strings,
so their SHA-256 is enough. Nothing here logs or returns a secret: errors name
the file, the entry and the key, never a value.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

__all__ = ["ROLES", "Credentials", "CredentialsError", "Identity", "load_credentials",
           "new_token", "password_entry"]

Role = Literal["viewer", "operator"]
ROLES: tuple[Role, ...] = ("viewer", "operator")
_SCRYPT = (16384, 8, 1)  # n, r, p: about 16 MB and tens of ms a check
_MIN_PASSWORD = 8


class CredentialsError(ValueError):
    """A credentials file that cannot be used (read, parsed, or an entry wrong)."""


@dataclass(frozen=True)
class Identity:
    """Who a request is: a user or a token's name, and its role."""

    name: str
    role: Role
    kind: Literal["user", "token", "anonymous"]

    def may(self, role: Role) -> bool:
        """Whether this identity has ``role`` (an operator may do what a viewer may)."""
        return ROLES.index(self.role) >= ROLES.index(role)


@dataclass(frozen=True)
class _User:
    name: str
    role: Role
    n: int
    r: int
    p: int
    salt: bytes
    digest: bytes


class Credentials:
    """The users and tokens of one file; look-ups are constant-time in the secret."""

    def __init__(self, users: dict[str, _User], tokens: dict[bytes, Identity]) -> None:
        self._users = users
        self._tokens = tokens

    @property
    def names(self) -> list[str]:
        return sorted([*self._users, *(t.name for t in self._tokens.values())])

    def login(self, name: str, password: str) -> Identity | None:
        """The user's identity if ``password`` is theirs, else None (the same work either
        way: an unknown name is checked against a dummy hash)."""
        user = self._users.get(name)
        n, r, p = (user.n, user.r, user.p) if user else _SCRYPT
        salt = user.salt if user else b"\0" * 16
        got = hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, maxmem=2**26,
                             dklen=32)
        if user is not None and hmac.compare_digest(got, user.digest):
            return Identity(user.name, user.role, "user")
        return None

    def token(self, token: str) -> Identity | None:
        """The identity of a bearer token, or None."""
        digest = hashlib.sha256(token.encode()).digest()
        for known, identity in self._tokens.items():  # every entry compared, in constant time
            if hmac.compare_digest(known, digest):
                return identity
        return None


def password_entry(name: str, role: Role, password: str) -> str:
    """The ``[[users]]`` TOML entry for ``name`` with ``password`` (hashed, salted).

    >>> password_entry("alice", "operator", "correct horse").splitlines()[:3]
    ['[[users]]', 'name = "alice"', 'role = "operator"']
    """
    _check_name(name)
    if role not in ROLES:
        raise CredentialsError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if len(password) < _MIN_PASSWORD:
        raise CredentialsError(f"a password has at least {_MIN_PASSWORD} characters")
    n, r, p = _SCRYPT
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, maxmem=2**26,
                            dklen=32)
    return (f'[[users]]\nname = "{name}"\nrole = "{role}"\n'
            f'password = "scrypt${n}${r}${p}${salt.hex()}${digest.hex()}"\n')


def new_token(name: str, role: Role) -> tuple[str, str]:
    """A new random token and its ``[[tokens]]`` TOML entry (which holds its SHA-256 only)."""
    _check_name(name)
    if role not in ROLES:
        raise CredentialsError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    token = secrets.token_urlsafe(32)
    digest = hashlib.sha256(token.encode()).hexdigest()
    return token, f'[[tokens]]\nname = "{name}"\nrole = "{role}"\nsha256 = "{digest}"\n'


def load_credentials(path: str | Path) -> Credentials:
    """Read a credentials file; :class:`CredentialsError` names what is wrong (no secret)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CredentialsError(f"credentials file {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CredentialsError(f"credentials file {path}: not TOML: {exc}") from None
    unknown = set(data) - {"users", "tokens"}
    if unknown:
        raise CredentialsError(f"credentials file {path}: unknown table(s) "
                               f"{', '.join(sorted(unknown))}; allowed: users, tokens")
    users: dict[str, _User] = {}
    for i, entry in enumerate(_entries(data, "users", path)):
        where = f"credentials file {path}: users[{i}]"
        name, role = _name_role(entry, where, {"name", "role", "password"})
        if name in users:
            raise CredentialsError(f"{where}: user {name!r} appears twice")
        users[name] = _parse_password(entry.get("password"), name, role, where)
    tokens: dict[bytes, Identity] = {}
    for i, entry in enumerate(_entries(data, "tokens", path)):
        where = f"credentials file {path}: tokens[{i}]"
        name, role = _name_role(entry, where, {"name", "role", "sha256"})
        digest = entry.get("sha256")
        try:
            raw = bytes.fromhex(digest) if isinstance(digest, str) else b""
        except ValueError:
            raw = b""
        if len(raw) != 32:
            raise CredentialsError(f"{where}: sha256 must be 64 hex digits (the SHA-256 of "
                                   f"the token)")
        tokens[raw] = Identity(name, role, "token")
    if not users and not tokens:
        raise CredentialsError(f"credentials file {path}: no [[users]] or [[tokens]]")
    return Credentials(users, tokens)


def _entries(data: dict[str, object], table: str, path: Path) -> list[dict[str, object]]:
    entries = data.get(table, [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise CredentialsError(f"credentials file {path}: {table} must be [[{table}]] entries")
    return entries


def _name_role(entry: dict[str, object], where: str, keys: set[str]) -> tuple[str, Role]:
    extra = set(entry) - keys
    if extra:
        raise CredentialsError(f"{where}: unknown key(s) {', '.join(sorted(extra))}; allowed: "
                               f"{', '.join(sorted(keys))}")
    name, role = entry.get("name"), entry.get("role")
    if not isinstance(name, str):
        raise CredentialsError(f"{where}: name must be a string")
    _check_name(name, where)
    if role not in ROLES:
        raise CredentialsError(f"{where}: role must be one of {', '.join(ROLES)}")
    return name, role


def _check_name(name: str, where: str = "credentials") -> None:
    if not (1 <= len(name) <= 64 and name.replace("-", "").replace("_", "").replace(".", "")
            .isalnum()):
        raise CredentialsError(f"{where}: a name is 1-64 letters, digits, '-', '_' or '.'")


def _parse_password(value: object, name: str, role: Role, where: str) -> _User:
    parts = value.split("$") if isinstance(value, str) else []
    try:
        if len(parts) != 6 or parts[0] != "scrypt":
            raise ValueError
        n, r, p = (int(v) for v in parts[1:4])
        salt, digest = bytes.fromhex(parts[4]), bytes.fromhex(parts[5])
        if not (2 <= n <= 2**20 and 1 <= r <= 32 and 1 <= p <= 16 and salt and len(digest) == 32):
            raise ValueError
    except ValueError:
        raise CredentialsError(f"{where}: password must be an entry made by `pitdispatch "
                               f"credentials user` (scrypt$n$r$p$salt$hash)") from None
    return _User(name, role, n, r, p, salt, digest)
