"""Bearer tokens with two roles: operators may change things, viewers (and everyone) may read.

Tokens come from `PRINTSERVER_TOKENS="operator:SECRET1,viewer:SECRET2"` or from the file named by
`PRINTSERVER_TOKENS_FILE` (the same `role:secret` entries, separated by commas or new lines, `#`
starts a comment). With no tokens configured nothing needs a token.
"""

from __future__ import annotations

import hmac
import os
from collections.abc import Mapping
from enum import Enum
from pathlib import Path


class Role(str, Enum):
    OPERATOR = "operator"
    VIEWER = "viewer"


class TokenError(ValueError):
    """A token list that cannot be used; the message names where and why."""


def parse_tokens(text: str, source: str = "PRINTSERVER_TOKENS") -> dict[str, Role]:
    tokens: dict[str, Role] = {}
    entries = [e.strip() for line in text.splitlines() for e in line.split("#", 1)[0].split(",")]
    for n, entry in enumerate(e for e in entries if e):
        role, sep, secret = entry.partition(":")
        if not sep or not secret.strip():
            raise TokenError(f"{source}: entry {n + 1} is not role:secret")
        try:
            r = Role(role.strip())
        except ValueError:
            raise TokenError(
                f"{source}: entry {n + 1}: unknown role {role.strip()!r}; the roles are operator and viewer"
            ) from None
        secret = secret.strip()
        if secret in tokens and tokens[secret] is not r:
            raise TokenError(f"{source}: entry {n + 1}: the same secret is given two roles")
        tokens[secret] = r
    return tokens


def tokens_from_env(environ: Mapping[str, str] = os.environ) -> dict[str, Role]:
    text = environ.get("PRINTSERVER_TOKENS")
    path = environ.get("PRINTSERVER_TOKENS_FILE")
    if text and path:
        raise TokenError("set PRINTSERVER_TOKENS or PRINTSERVER_TOKENS_FILE, not both")
    if path:
        try:
            return parse_tokens(Path(path).read_text(), source=path)
        except OSError as e:
            raise TokenError(f"{path}: cannot read the token file: {e.strerror}") from None
    return parse_tokens(text or "")


class AuthError(Exception):
    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status, self.detail = status, detail


def role_of(tokens: Mapping[str, Role], authorization: str | None) -> Role:
    """The role of an `Authorization` header value; AuthError 401 when it is missing or unknown."""
    if authorization is None:
        raise AuthError(401, "this request changes something: send Authorization: Bearer TOKEN")
    scheme, _, token = authorization.strip().partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise AuthError(401, "the Authorization header must be: Bearer TOKEN")
    return token_role(tokens, token.strip())


def token_role(tokens: Mapping[str, Role], token: str) -> Role:
    """The role of a token (from a header, or a websocket's query or auth message); AuthError 401
    when it is unknown."""
    given = token.encode()
    found = None
    # Compare against every token, so the time taken does not tell how close a guess was.
    for secret, role in tokens.items():
        if hmac.compare_digest(secret.encode(), given):
            found = role
    if found is None:
        raise AuthError(401, "unknown token")
    return found


def require_operator(tokens: Mapping[str, Role], authorization: str | None) -> None:
    if not tokens:
        return
    if role_of(tokens, authorization) is not Role.OPERATOR:
        raise AuthError(403, "a viewer's token may only read; this request needs an operator's token")
