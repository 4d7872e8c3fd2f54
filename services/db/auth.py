"""Bearer tokens with roles for the database's REST API.

Three roles, ordered, each including the rights of the ones before it:

- ``reader``: rescue teams. Survivors, sightings, coverage, damage, alerts and UAVs, but never a face
  encoding (biometric data stays with the ground station);
- ``responder``: also acknowledges and resolves alerts, and sees a survivor's face thumbnail (a team
  looking for a person needs the face; faces are personal data, so a ``reader`` does not see them);
- ``admin``: also uploads and downloads models and may read face encodings.

Tokens come from a YAML file (``tokens: [{name, role, token}]``) or from the environment
(``DREUS_DB_TOKENS=name:role:token,...``). Only each token's SHA-256 digest is kept after loading, so a
memory dump or a stray ``repr`` does not leak a usable token. A presented token is hashed and compared
with *every* entry by :func:`hmac.compare_digest`, without stopping at the first match, so the time taken
does not tell which entry (if any) matched. SHA-256 without a salt is enough here because tokens are long
random strings, not passwords: there is no dictionary to attack.

The service refuses to start without tokens rather than start open.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import yaml
from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPBearer

from services.common.config import ConfigError

ROLES = ("reader", "responder", "admin")
MIN_TOKEN_LEN = 16
ENV_VAR = "DREUS_DB_TOKENS"
_NAME = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")  # it is stored as acknowledged_by / created_by (64 chars)


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode("utf-8")).digest()


def role_at_least(role: str, needed: str) -> bool:
    """Whether ``role`` includes the rights of ``needed`` (both in :data:`ROLES`)."""
    return ROLES.index(role) >= ROLES.index(needed)


@dataclass(frozen=True)
class Principal:
    """Who made a request: the token's name (recorded on acks and uploads) and role."""

    name: str
    role: str

    def can(self, needed: str) -> bool:
        return role_at_least(self.role, needed)


@dataclass(frozen=True)
class TokenEntry:
    """One configured token, as its SHA-256 digest only."""

    name: str
    role: str
    digest: bytes

    def __repr__(self) -> str:  # the digest is not secret, but it has no business in logs either
        return f"TokenEntry(name={self.name!r}, role={self.role!r})"


@dataclass(frozen=True)
class AuthConfig:
    """The configured tokens; build it with :meth:`from_file`, :meth:`from_env` or :meth:`from_entries`."""

    tokens: tuple[TokenEntry, ...]

    def __post_init__(self) -> None:
        if not self.tokens:
            raise ConfigError("no API tokens configured: give a tokens file or set " + ENV_VAR)

    @classmethod
    def from_entries(cls, entries: Iterable[Mapping[str, object]], *, source: str = "tokens") -> AuthConfig:
        """Validate ``{name, role, token}`` mappings; a bad one is a ConfigError naming ``source`` and entry."""
        out: list[TokenEntry] = []
        names: set[str] = set()
        digests: set[bytes] = set()
        for i, entry in enumerate(entries):
            where = f"{source}: entry {i + 1}"
            if not isinstance(entry, Mapping):
                raise ConfigError(f"{where}: expected a mapping with name, role and token")
            unknown = sorted(set(map(str, entry)) - {"name", "role", "token"})
            if unknown:
                raise ConfigError(f"{where}: unknown key {unknown[0]!r} (known: name, role, token)")
            name, role, token = entry.get("name"), entry.get("role"), entry.get("token")
            if not isinstance(name, str) or not _NAME.match(name):
                raise ConfigError(f"{where}: name {name!r} must be 1-64 of A-Z a-z 0-9 _ . @ -")
            where = f"{source}: entry {name!r}"
            if role not in ROLES:
                raise ConfigError(f"{where}: role {role!r} is not one of {', '.join(ROLES)}")
            if not isinstance(token, str) or len(token) < MIN_TOKEN_LEN:
                raise ConfigError(f"{where}: token must be a string of at least {MIN_TOKEN_LEN} characters")
            if token != token.strip() or any(c.isspace() or c == "," for c in token):
                raise ConfigError(f"{where}: token must not contain whitespace or commas")
            digest = _digest(token)
            if name in names:
                raise ConfigError(f"{where}: duplicate name")
            if digest in digests:
                raise ConfigError(f"{where}: duplicate token (each name needs its own)")
            names.add(name)
            digests.add(digest)
            out.append(TokenEntry(name, str(role), digest))
        if not out:
            raise ConfigError(f"no API tokens configured: {source} has none")
        return cls(tuple(out))

    @classmethod
    def from_file(cls, path: str | Path) -> AuthConfig:
        """Tokens from a YAML file ``tokens: [{name: ..., role: ..., token: ...}]``."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read tokens file ({exc.strerror})") from None
        except yaml.YAMLError:
            raise ConfigError(f"{path}: tokens file is not valid YAML") from None
        if not isinstance(data, dict) or not isinstance(data.get("tokens"), list):
            raise ConfigError(f"{path}: expected a mapping with a list 'tokens: [{{name, role, token}}]'")
        return cls.from_entries(data["tokens"], source=str(path))

    @classmethod
    def from_env(cls, var: str = ENV_VAR, environ: Mapping[str, str] | None = None) -> AuthConfig:
        """Tokens from ``$var`` = ``name:role:token,name:role:token`` (a token may not contain a comma)."""
        raw = (os.environ if environ is None else environ).get(var, "").strip()
        if not raw:
            raise ConfigError(f"no API tokens configured: give a tokens file or set {var}=name:role:token,...")
        entries = []
        for i, item in enumerate(raw.split(",")):
            parts = item.strip().split(":", 2)
            if len(parts) != 3:
                raise ConfigError(f"{var}: entry {i + 1} must look like name:role:token")
            entries.append(dict(zip(("name", "role", "token"), parts, strict=True)))
        return cls.from_entries(entries, source=var)

    @classmethod
    def load(cls, path: str | None, environ: Mapping[str, str] | None = None) -> AuthConfig:
        """The tokens file if ``path`` is given, else ``$DREUS_DB_TOKENS``."""
        return cls.from_file(path) if path else cls.from_env(environ=environ)

    def authenticate(self, token: str) -> Principal | None:
        """The principal whose token this is, else None; constant time in which entry matches."""
        presented = _digest(token)
        found: TokenEntry | None = None
        for entry in self.tokens:  # no early exit: every entry costs one compare_digest
            if hmac.compare_digest(presented, entry.digest):
                found = entry
        return None if found is None else Principal(found.name, found.role)


def _unauthorized(reason: str) -> HTTPException:
    return HTTPException(401, detail=reason, headers={"WWW-Authenticate": "Bearer"})


def principal_from(request: Request, auth: AuthConfig) -> Principal:
    """The request's principal from ``Authorization: Bearer <token>``, else a 401 HTTPException."""
    header = request.headers.get("authorization")
    if header is None:
        raise _unauthorized("missing Authorization header (expected: Authorization: Bearer <token>)")
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token or " " in token:
        raise _unauthorized("malformed Authorization header (expected: Authorization: Bearer <token>)")
    principal = auth.authenticate(token)
    if principal is None:
        raise _unauthorized("invalid token")
    return principal


#: the bearer scheme, declared so that the OpenAPI document (and its /docs page) knows how to authorise;
#: it reads nothing itself (auto_error off): ``principal_from`` checks the header, in constant time
BEARER = HTTPBearer(auto_error=False, description="an API token: `Authorization: Bearer <token>`")


def require(role: str) -> Callable[[Request], Principal]:
    """A FastAPI dependency: the request's :class:`Principal`, if its role includes ``role``.

    The token store is read from ``request.app.state.auth`` (set by ``create_app``). 401 (with
    ``WWW-Authenticate: Bearer``) for a missing, malformed or unknown token, 403 for a role too low.
    """
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (one of {', '.join(ROLES)})")

    async def dependency(request: Request, _scheme: Annotated[object, Depends(BEARER)] = None) -> Principal:
        # async: hashing is cheap, skip the thread pool; ``BEARER`` only declares the scheme in OpenAPI
        principal = principal_from(request, request.app.state.auth)
        if not principal.can(role):
            raise HTTPException(403, detail=f"this needs the {role!r} role (token {principal.name!r} is "
                                            f"{principal.role!r})")
        return principal

    dependency.__name__ = f"require_{role}"
    return dependency
