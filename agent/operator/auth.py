"""HTTP access of the operator view: one bearer token.

- every action (POST) needs `Authorization: Bearer <token>`: none -> 401, a wrong one -> 403;
- read endpoints are open on a loopback listener; on any other they need the token too, as the
  header or, for what a browser fetches by itself (the EventSource, the MJPEG `<img>`), as the
  `pickcell_token` cookie the page sets once the operator typed the token in. Actions never
  accept the cookie (a cookie rides along on a forged cross-site POST; a header does not).

The token comes from `--token-file` or is generated at start (printed once to stderr).
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from pathlib import Path

from fastapi import HTTPException, Request

from schemas.errors import ConfigError

COOKIE = "pickcell_token"
MIN_TOKEN_CHARS = 16


def load_token(path: Path | None) -> tuple[str, bool]:
    """(the token, whether it was generated now)."""
    if path is None:
        return secrets.token_urlsafe(24), True
    try:
        token = Path(path).read_text(encoding="utf-8").strip()
    except OSError as e:
        raise ConfigError(f"--token-file {path}: {e.strerror or e}") from None
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise ConfigError(f"--token-file {path}: the token must be one word of at least {MIN_TOKEN_CHARS} characters")
    return token, False


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _bearer(request: Request) -> str | None:
    h = request.headers.get("authorization")
    if h is None:
        return None
    scheme, _, value = h.partition(" ")
    return value.strip() if scheme.lower() == "bearer" else ""


class Auth:
    def __init__(self, token: str, *, reads_need_token: bool) -> None:
        self._token = token.encode()
        self.reads_need_token = reads_need_token

    def _check(self, given: str | None) -> None:
        if given is None:
            raise HTTPException(401, "missing token: send Authorization: Bearer <token>",
                                headers={"WWW-Authenticate": "Bearer"})
        if not hmac.compare_digest(given.encode(), self._token):
            raise HTTPException(403, "wrong token")

    def action(self, request: Request) -> None:
        """A FastAPI dependency of every action."""
        self._check(_bearer(request))

    def read(self, request: Request) -> None:
        """A FastAPI dependency of every read endpoint."""
        if self.reads_need_token:
            given = _bearer(request)
            self._check(given if given is not None else request.cookies.get(COOKIE))
