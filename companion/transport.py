"""How a companion reaches its neighbours and the ground: one collaborator, two kinds.

`HubLinks` (`--links hub`, the default): every neighbour message, heartbeat, verdict,
counter and text goes to the simulator's link hub, which emulates the links and
forwards; a range topology's links in force come from the hub's FLEET_LINKS.

`DirectLinks` (`--links direct`): the companion binds its own address from the fleet
file (`fleettrack.fleetfile`) and sends each round message straight to its slot
neighbours' addresses; the final estimate of each step also goes to the recorder (the
simulator's hub port, which records it and forwards nothing), with the heartbeat,
counters, verdicts and texts. A range topology's links in force are the neighbours
heard within a timeout (`fleettrack.core.arrivals`).

Both take raw frames and a `sendto` the shell gives them once its socket is open;
what they send is counted in the shell's counters (`neighbour_bytes`, `ground_bytes`).
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

from fleettrack.core.arrivals import ArrivalLinks
from fleettrack.core.topology import Graph
from fleettrack.fleetfile import FleetFile
from fleettrack.runtime import resolve_udp

Addr = tuple[str, int]
SendTo = Callable[[bytes, Addr], None]

ARRIVAL_TIMEOUT_STEPS = 5
"""Direct links, range topology: a neighbour unheard for this many steps is out of range."""


class Links(Protocol):
    local: Addr
    """The address this companion binds."""

    async def open(self, sendto: SendTo) -> None: ...

    def send_round(self, raws: Sequence[bytes], final: bool) -> None:
        """One round message (its frames), to the neighbours; `final`: the step's estimate."""

    def send_to_ground(self, raw: bytes) -> None:
        """A heartbeat, counters, a verdict or a text, to who records and shows the run."""

    def heard(self, uav: int, t_s: float) -> None:
        """A neighbour's message stamped `t_s` arrived."""

    def neighbours_in_force(self, t_s: float) -> Mapping[int, int] | None:
        """The step's neighbours in force with their degrees; None: the hub tells them."""


class HubLinks:
    def __init__(self, local: Addr, hub: Addr, counters: collections.Counter[str]):
        self.local, self._hub_name, self.counters = local, hub, counters
        self.hub: Addr | None = None
        self._sendto: SendTo | None = None

    async def open(self, sendto: SendTo) -> None:
        self.hub = await resolve_udp(*self._hub_name)
        self._sendto = sendto

    def send_round(self, raws: Sequence[bytes], final: bool) -> None:
        for raw in raws:
            self.send_to_ground(raw)

    def send_to_ground(self, raw: bytes) -> None:
        if self._sendto is not None and self.hub is not None:
            self._sendto(raw, self.hub)
            self.counters["ground_bytes"] += len(raw)

    def heard(self, uav: int, t_s: float) -> None:
        pass

    def neighbours_in_force(self, t_s: float) -> Mapping[int, int] | None:
        return None


class DirectLinks:
    def __init__(self, fleet: FleetFile, uav: int, slots: Graph, dt_s: float,
                 counters: collections.Counter[str]):
        self.fleet, self.uav, self.counters = fleet, uav, counters
        self.local = fleet.address(uav)
        self.neighbours = slots.neighbours(uav)
        self.addresses: list[Addr] = []
        self.recorder: Addr | None = None
        self.arrivals = (ArrivalLinks(slots, uav, ARRIVAL_TIMEOUT_STEPS * dt_s)
                         if slots.spec.dynamic else None)
        self._sendto: SendTo | None = None

    async def open(self, sendto: SendTo) -> None:
        """Resolve the neighbours' and the recorder's addresses once (a host name in
        sendto would be a lookup per datagram)."""
        self.addresses = [await resolve_udp(*self.fleet.address(j)) for j in self.neighbours]
        if self.fleet.recorder is not None:
            self.recorder = await resolve_udp(*self.fleet.recorder)
        self._sendto = sendto

    def send_round(self, raws: Sequence[bytes], final: bool) -> None:
        if self._sendto is None:
            return
        for addr in self.addresses:
            for raw in raws:
                self._sendto(raw, addr)
                self.counters["neighbour_bytes"] += len(raw)
        if final:  # the recorder's copy: the run is scored from its tlog
            for raw in raws:
                self.send_to_ground(raw)

    def send_to_ground(self, raw: bytes) -> None:
        if self._sendto is not None and self.recorder is not None:
            self._sendto(raw, self.recorder)
            self.counters["ground_bytes"] += len(raw)

    def heard(self, uav: int, t_s: float) -> None:
        if self.arrivals is not None:
            self.arrivals.heard(uav, t_s)

    def neighbours_in_force(self, t_s: float) -> Mapping[int, int] | None:
        return None if self.arrivals is None else self.arrivals.in_force(t_s)
