"""The fleet file: where each companion and the recorder listen, for direct links. Pure.

With `--links direct` every companion sends its neighbour messages straight to its
neighbours' addresses, read from one TOML file that every member of the fleet holds:

    [recorder]              # optional: who records the run (the simulator's hub port)
    host = "127.0.0.1"
    port = 15000

    [[member]]              # one per follower of the scenario
    id = 1
    host = "10.77.0.1"      # an IPv4/IPv6 address or a host name
    port = 15021

`load_fleet_file(path, n)` checks it against a scenario of `n` followers and raises
`FleetFileError` (a ValueError) with one line naming the file, the entry and what to
fix: an unknown key, an id outside 1..n, a duplicate id or address, a bad host or
port, a follower of the scenario with no entry. `loopback_fleet_text` writes the file
`fleettrack up --links direct` uses: the port plan's companion ports on 127.0.0.1.
"""

from __future__ import annotations

import ipaddress
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleettrack.ports import PortPlan

Addr = tuple[str, int]

_HOSTNAME = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_MEMBER_KEYS = frozenset({"id", "host", "port"})
_RECORDER_KEYS = frozenset({"host", "port"})


class FleetFileError(ValueError):
    """A fleet file that cannot be flown: the message says where and what to fix."""


@dataclass(frozen=True, slots=True)
class FleetFile:
    members: dict[int, Addr]
    """Follower id -> (host, port) it binds and its neighbours send to."""
    recorder: Addr | None = None
    """Where each companion sends its final estimates, heartbeats, verdicts and texts."""

    def address(self, uav: int) -> Addr:
        try:
            return self.members[uav]
        except KeyError:
            raise FleetFileError(f"the fleet file has no [[member]] with id = {uav}") from None


def _check_host(where: str, host: Any) -> str:
    if not isinstance(host, str) or not host:
        raise FleetFileError(f"{where}: host must be a non-empty string, got {host!r}")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME.match(host) or host.replace(".", "").isdigit():
            raise FleetFileError(f"{where}: host {host!r} is neither an IP address nor a "
                                 "host name") from None
    return host


def _check_port(where: str, port: Any) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise FleetFileError(f"{where}: port must be an integer 1..65535, got {port!r}")
    return port


def _check_keys(where: str, table: Any, allowed: frozenset[str]) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise FleetFileError(f"{where} must be a table")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise FleetFileError(f"{where}: unknown key {unknown[0]!r} (allowed: "
                             f"{', '.join(sorted(allowed))})")
    missing = sorted(allowed - set(table))
    if missing:
        raise FleetFileError(f"{where}: missing {missing[0]!r}")
    return table


def parse_fleet(doc: dict[str, Any], n: int, name: str = "fleet file") -> FleetFile:
    """A parsed TOML document checked against a scenario of `n` followers."""
    unknown = sorted(set(doc) - {"member", "recorder"})
    if unknown:
        raise FleetFileError(f"{name}: unknown table {unknown[0]!r} (allowed: member, "
                             "recorder)")
    rows = doc.get("member")
    if not isinstance(rows, list) or not rows:
        raise FleetFileError(f"{name}: no [[member]] entries (one per follower, 1..{n})")
    members: dict[int, Addr] = {}
    seen: dict[Addr, int] = {}
    for k, row in enumerate(rows, 1):
        where = f"{name}: [[member]] #{k}"
        row = _check_keys(where, row, _MEMBER_KEYS)
        uav = row["id"]
        if isinstance(uav, bool) or not isinstance(uav, int):
            raise FleetFileError(f"{where}: id must be an integer, got {uav!r}")
        if not 1 <= uav <= n:
            raise FleetFileError(f"{where}: id {uav} is outside the scenario's fleet 1..{n}")
        where = f"{name}: member {uav}"
        if uav in members:
            raise FleetFileError(f"{where}: duplicate id (listed twice)")
        addr = (_check_host(where, row["host"]), _check_port(where, row["port"]))
        if addr in seen:
            raise FleetFileError(f"{where}: address {addr[0]}:{addr[1]} is already member "
                                 f"{seen[addr]}'s")
        seen[addr] = uav
        members[uav] = addr
    missing = [i for i in range(1, n + 1) if i not in members]
    if missing:
        raise FleetFileError(f"{name}: no [[member]] for follower {missing[0]} (the scenario "
                             f"flies 1..{n})")
    recorder = None
    if "recorder" in doc:
        where = f"{name}: [recorder]"
        table = _check_keys(where, doc["recorder"], _RECORDER_KEYS)
        recorder = (_check_host(where, table["host"]), _check_port(where, table["port"]))
        if recorder in seen:
            raise FleetFileError(f"{where}: address {recorder[0]}:{recorder[1]} is already "
                                 f"member {seen[recorder]}'s")
    return FleetFile(dict(sorted(members.items())), recorder)


def load_fleet_file(path: str | Path, n: int) -> FleetFile:
    """Read and check the fleet file at `path` for a scenario of `n` followers."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as exc:
        raise FleetFileError(f"cannot read fleet file {p}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FleetFileError(f"fleet file {p} is not valid TOML: {exc}") from None
    return parse_fleet(doc, n, str(p))


def fleet_text(fleet: FleetFile) -> str:
    """The TOML of `fleet`, as `load_fleet_file` reads it."""
    lines = []
    if fleet.recorder is not None:
        lines += ["[recorder]", f'host = "{fleet.recorder[0]}"', f"port = {fleet.recorder[1]}",
                  ""]
    for uav, (host, port) in fleet.members.items():
        lines += ["[[member]]", f"id = {uav}", f'host = "{host}"', f"port = {port}", ""]
    return "\n".join(lines)


def loopback_fleet(plan: PortPlan, n: int, host: str = "127.0.0.1") -> FleetFile:
    """The fleet of `n` on one machine: each companion on its port of `plan`, the recorder
    on the plan's hub port (the simulator's)."""
    return FleetFile({i: (host, plan.companion(i)) for i in range(1, n + 1)},
                     (host, plan.hub))
