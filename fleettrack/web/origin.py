"""Who may talk to the web view: the request's `Host`, its `Origin`, the page's token (pure).

A page the operator opens from anywhere else must not drive the fleet nor read it:
a browser lets any page open a WebSocket to ``ws://127.0.0.1:PORT/ws`` (WebSockets
are not held to the same-origin policy) and, by DNS rebinding, load our page under
a name the attacker controls. So `OriginPolicy` checks, for every request:

- **Host** names the address the server is bound to, with its port: for a loopback
  bind ``127.0.0.1``, ``localhost`` or ``[::1]``; for a wildcard bind (``0.0.0.0``,
  ``::``) any IP literal or ``localhost`` (an IP literal cannot be rebound; a name
  can); otherwise the bound host itself; and any ``host[:port]`` the operator
  allowed (``fleettrack web --allow-host``: an SSH tunnel's ``localhost:9000``, a
  reverse proxy's name). A rebound name (``Host: evil.example``) gets no page.
- **Origin**, on ``/ws``, is the page's own (``http://`` + the request's Host). A
  browser always sends it on a WebSocket handshake (RFC 6455 4.1); a client that is
  not a browser may leave it out, and is then held by the token alone.
- **token**, on ``/ws``, is the random one of this run that the served page carries:
  a page of another origin cannot read our page, so it cannot know it.

`check` returns None (allowed) or the reason for the refusal, one short line; the
server answers 421 (wrong Host) or 403 (wrong Origin, token) and counts it.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from dataclasses import dataclass, field
from urllib.parse import urlsplit

LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "[::1]"})
WILDCARD_BINDS = frozenset({"", "0.0.0.0", "::", "[::]"})
REFUSALS = ("host", "origin", "token")
"""The kinds of refusal, as the server counts them."""


def new_token() -> str:
    """A per-run token for the page: 128 random bits, URL-safe."""
    return secrets.token_urlsafe(16)


def split_host(value: str) -> tuple[str, int] | None:
    """A Host header (or an origin's netloc) as (lower-case name, port), port 80 if absent;
    None when it is not a host[:port]. IPv6 literals keep their brackets."""
    text = value.strip().lower()
    if not text or any(c in text for c in "/@?#\\ \t"):
        return None
    if text.startswith("["):
        end = text.find("]")
        if end < 0:
            return None
        name, rest = text[:end + 1], text[end + 1:]
        try:
            ipaddress.IPv6Address(name[1:-1])
        except ValueError:
            return None
    else:
        name, sep, rest = text.partition(":")
        rest = sep + rest
    if not rest:
        return (name, 80) if name else None
    if not rest.startswith(":") or not rest[1:].isdigit() or len(rest) > 6:
        return None
    port = int(rest[1:])
    return (name, port) if name and 0 < port <= 65535 else None


def _ip_literal(name: str) -> bool:
    try:
        ipaddress.ip_address(name[1:-1] if name.startswith("[") else name)
    except ValueError:
        return False
    return True


def _bound_name(host: str) -> str:
    name = host.strip().lower()
    if ":" in name and not name.startswith("["):
        name = f"[{name}]"  # an IPv6 literal as a Host header spells it
    return name


@dataclass(frozen=True, slots=True)
class OriginPolicy:
    """The checks for a server bound to `host`:`port`, whose page carries `token`."""

    host: str
    port: int
    token: str = field(default_factory=new_token)
    allowed: tuple[str, ...] = ()
    """More Host values to accept, ``host[:port]`` (port 80 if absent)."""

    def __post_init__(self) -> None:
        bad = [h for h in self.allowed if split_host(h) is None]
        if bad:
            raise ValueError(f"--allow-host must be host[:port], got {bad[0]!r}")

    @property
    def loopback(self) -> bool:
        name = _bound_name(self.host)
        if name in LOOPBACK_NAMES:
            return True
        try:
            return ipaddress.ip_address(name.strip("[]")).is_loopback
        except ValueError:
            return False

    def host_ok(self, value: str | None) -> bool:
        """Whether a Host header names this server (see the module docstring)."""
        parsed = split_host(value) if value else None
        if parsed is None:
            return False
        if any(split_host(h) == parsed for h in self.allowed):
            return True
        if parsed[1] != self.port:
            return False
        name = parsed[0]
        bound = _bound_name(self.host)
        if bound in WILDCARD_BINDS:
            return name == "localhost" or _ip_literal(name)
        if self.loopback:
            return name in LOOPBACK_NAMES or name == bound
        return name == bound

    def origin_ok(self, origin: str | None, host: str) -> bool:
        """Whether an Origin header is the page's own (``http://`` + Host); None (no
        header: not a browser) passes, the literal ``null`` (a sandboxed page) does not."""
        if origin is None:
            return True
        parts = urlsplit(origin.strip().lower())
        if parts.scheme != "http" or parts.path not in ("", "/") or parts.query:
            return False
        return split_host(parts.netloc) == split_host(host)

    def token_ok(self, token: str | None) -> bool:
        return token is not None and hmac.compare_digest(token.encode(), self.token.encode())

    def check(self, host: str | None, origin: str | None = None, token: str | None = None,
              *, socket: bool = False) -> str | None:
        """None if the request may go on; else the refusal's kind (one of `REFUSALS`).
        `socket`: the request is for ``/ws`` (Origin and token checked too)."""
        if host is None or not self.host_ok(host):
            return "host"
        if not socket:
            return None
        if not self.origin_ok(origin, host):
            return "origin"
        if not self.token_ok(token):
            return "token"
        return None
