"""A fleet on a real network: one Linux network namespace per companion (root only).

`NetnsPlan` is pure: the names, the addresses and every `ip`, `iptables` and `tc`
command of a harness, as argument lists. `Netns` runs them, starts processes inside
the namespaces and turns faults into network events; `cleanup(prefix)` removes what a
run left behind, even one killed with -9.

What one run of prefix P (``ft<pid>x<hex>``, unique per run) creates, nothing of it in
the root namespace:

    P-air     the radio: bridge ``br0``; port ``c<i>`` is follower i's end of its air veth
    P-sim     the simulator: address 10.78.0.1 (on its loopback); port ``w<i>`` is the
              wire to follower i (its sensor and autopilot, as a serial cable would be)
    P-c<i>    companion i: address 10.77.0.<i> (on its loopback), ``air0`` to the bridge
              (routes 10.77.0.0/24), ``wire0`` to the simulator (route 10.78.0.1/32);
              10.79.0.<i> is its pty bridge's, the serial line's far end on the wire

The addresses sit on each namespace's loopback and the veths carry routes only, so a
companion keeps one address whichever link a packet takes: taking its air veth down
cuts it from every neighbour and leaves its sensor and autopilot up, as a radio out of
range would. The simulator namespace forwards nothing (a new namespace's default), so
no neighbour message can go round the air through it, and nothing is routed outside.

Faults, each a real network event: `cut(i)` sets the bridge's end of i's air veth down
(i hears nobody and nobody hears i; `restore(i)` sets it up); `cut(i, j)` makes each of i
and j drop what comes from the other (iptables); `loss(i, p)` drops each
datagram i receives over the air with probability p (iptables statistic; the kernel's
randomness, not seeded); `rate(i, bit_s)` shapes what i sends into the air (tc tbf).
Every rule and qdisc lives in a namespace of the run and goes with it.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from fleettrack.fleetfile import FleetFile
from fleettrack.ports import PortPlan

AIR_NET = "10.77.0"
SIM_ADDRESS = "10.78.0.1"
SERIAL_NET = "10.79.0"
SERIAL_BAUD = 921600
"""The companion UART's rate the pty links are named with (ArduPilot's SERIALn_BAUD 921)."""
MAX_MEMBERS = 250
"""Followers one plan can hold (10.77.0.1 .. 10.77.0.250)."""
NETNS_DIR = Path("/run/netns")
_PREFIX = re.compile(r"^ft(\d+)x[0-9a-f]+$")
_CLONE_NEWNET = 0x40000000


class NetnsError(RuntimeError):
    """The machine cannot make the harness (not root, no `ip`), or a command failed."""


def new_prefix(pid: int | None = None) -> str:
    """A run's unique name prefix: ``ft<pid>x<4 hex>``; `stale_prefixes` reads the pid."""
    return f"ft{os.getpid() if pid is None else pid}x{secrets.token_hex(2)}"


def check_prefix(text: str) -> str:
    """`text` if it is a run's prefix as `new_prefix` makes them, else ValueError."""
    if not _PREFIX.match(text):
        raise ValueError(f"netns prefix must look like ft<pid>x<hex> (see `fleettrack netns "
                         f"list`), got {text!r}")
    return text


def unavailable() -> str | None:
    """Why this machine cannot make namespaces (one line), or None when it can."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    for tool in ("ip", "iptables", "tc"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed (iproute2, iptables)"
    return None


@dataclass(frozen=True, slots=True)
class NetnsPlan:
    """Names, addresses and commands of a harness of `n` companions. Pure."""

    prefix: str
    n: int

    def __post_init__(self) -> None:
        check_prefix(self.prefix)
        if not 1 <= self.n <= MAX_MEMBERS:
            raise ValueError(f"a netns fleet holds 1..{MAX_MEMBERS} companions, got {self.n}")

    # -- names and addresses
    @property
    def air(self) -> str:
        return f"{self.prefix}-air"

    @property
    def sim(self) -> str:
        return f"{self.prefix}-sim"

    def companion(self, i: int) -> str:
        self._check(i)
        return f"{self.prefix}-c{i}"

    @property
    def namespaces(self) -> list[str]:
        return [self.air, self.sim] + [self.companion(i) for i in range(1, self.n + 1)]

    def address(self, i: int) -> str:
        """Companion i's address (its namespace's own, on the air and on the wire)."""
        self._check(i)
        return f"{AIR_NET}.{i}"

    def serial_address(self, i: int) -> str:
        """The address of companion i's pty bridge: the simulator's end of its serial line
        sends there, over the wire."""
        self._check(i)
        return f"{SERIAL_NET}.{i}"

    @property
    def sim_address(self) -> str:
        return SIM_ADDRESS

    def _check(self, i: int) -> None:
        if not 1 <= i <= self.n:
            raise ValueError(f"companion must be 1..{self.n}, got {i}")

    # -- commands
    @staticmethod
    def ip(ns: str, *args: str) -> list[str]:
        return ["ip", "-n", ns, *args]

    @staticmethod
    def exec_in(ns: str, argv: Sequence[str]) -> list[str]:
        """`argv` run inside namespace `ns` (ip netns exec: the same pid, the same env)."""
        return ["ip", "netns", "exec", ns, *argv]

    def setup(self) -> list[list[str]]:
        """Every command that builds the harness, in order (after `ip netns add` of each
        of `namespaces`)."""
        ip, air, sim = self.ip, self.air, self.sim
        out = [ip(air, "link", "add", "br0", "type", "bridge"),
               ip(air, "link", "set", "br0", "up"),
               ip(sim, "link", "set", "lo", "up"),
               ip(sim, "addr", "add", f"{SIM_ADDRESS}/32", "dev", "lo")]
        for i in range(1, self.n + 1):
            c, a = self.companion(i), self.address(i)
            out += [ip(air, "link", "add", f"c{i}", "type", "veth", "peer", "name", "air0",
                       "netns", c),
                    ip(air, "link", "set", f"c{i}", "master", "br0", "up"),
                    ip(sim, "link", "add", f"w{i}", "type", "veth", "peer", "name", "wire0",
                       "netns", c),
                    ip(sim, "link", "set", f"w{i}", "up"),
                    ip(sim, "route", "add", f"{a}/32", "dev", f"w{i}"),
                    ip(sim, "route", "add", f"{self.serial_address(i)}/32", "dev", f"w{i}"),
                    ip(c, "link", "set", "lo", "up"),
                    ip(c, "addr", "add", f"{a}/32", "dev", "lo"),
                    ip(c, "addr", "add", f"{self.serial_address(i)}/32", "dev", "lo"),
                    ip(c, "link", "set", "air0", "up"),
                    ip(c, "link", "set", "wire0", "up"),
                    ip(c, "route", "add", f"{AIR_NET}.0/24", "dev", "air0"),
                    ip(c, "route", "add", f"{SIM_ADDRESS}/32", "dev", "wire0")]
        return out

    def link(self, i: int, up: bool) -> list[list[str]]:
        """Companion i's air veth (the bridge's end) up or down."""
        return [self.ip(self.air, "link", "set", f"c{self._checked(i)}",
                        "up" if up else "down")]

    def _checked(self, i: int) -> int:
        self._check(i)
        return i

    def _rule(self, i: int, verb: str, chain: str, *match: str) -> list[str]:
        return self.exec_in(self.companion(i), [
            "iptables", "-w", verb, chain, *match,
            "-m", "comment", "--comment", self.prefix, "-j", "DROP"])

    def pair(self, i: int, j: int, cut: bool, both: bool = True) -> list[list[str]]:
        """The link between i and j cut (each drops what comes from the other, so the
        datagrams vanish as over a radio, no send fails) or restored; with `both` False,
        only i -> j (j drops what comes from i)."""
        if i == j:
            raise ValueError(f"a link joins two companions, got {i} and {j}")
        self._check(j)
        verb = "-A" if cut else "-D"
        rules = [self._rule(j, verb, "INPUT", "-s", self.address(i))]
        return rules + [self._rule(i, verb, "INPUT", "-s", self.address(j))] if both else rules

    def loss(self, i: int, p: float, on: bool) -> list[list[str]]:
        """Each datagram i receives over the air dropped with probability p (or not)."""
        if not 0.0 < p <= 1.0:
            raise ValueError(f"loss probability must be in (0, 1], got {p!r}")
        return [self._rule(i, "-A" if on else "-D", "INPUT", "-i", "air0", "-m", "statistic",
                           "--mode", "random", "--probability", f"{p:.6f}")]

    def rate(self, i: int, bit_s: int | None) -> list[list[str]]:
        """What i sends into the air limited to `bit_s` (token bucket), or unlimited."""
        c = self.companion(i)
        if bit_s is None:
            return [["tc", "-n", c, "qdisc", "del", "dev", "air0", "root"]]
        if isinstance(bit_s, bool) or not isinstance(bit_s, int) or bit_s < 8000:
            raise ValueError(f"rate must be an integer >= 8000 bit/s, got {bit_s!r}")
        burst = max(1600, bit_s // 8 // 50)  # 20 ms of the rate, at least one full datagram
        return [["tc", "-n", c, "qdisc", "replace", "dev", "air0", "root", "tbf",
                 "rate", f"{bit_s}bit", "burst", str(burst), "latency", "100ms"]]


@dataclass(frozen=True, slots=True)
class NetnsPlacement:
    """A fleet's processes in the namespaces of `plan` (`fleettrack.launcher.Placement`):
    the simulator in its own, bound to its address; each companion in its own, bound to
    its address. With `serial`, each companion reaches its autopilot over a pty pair
    (`fleettrack.ptybridge` in its namespace, ``--autopilot serial:/dev/pts/N:921600``)
    and the simulator sends what is the companion's to the bridge; without, over UDP as
    on loopback. The ground output reaches the launcher on a socket it opens inside the
    simulator's namespace: the one thing that joins the run to this machine's own
    network, by copying MAVLink, not by routing."""

    plan: NetnsPlan
    serial: bool = True

    def companion_argv(self, uav: int, argv: list[str]) -> list[str]:
        return self.plan.exec_in(self.plan.companion(uav), argv)

    def sim_argv(self, argv: list[str]) -> list[str]:
        return self.plan.exec_in(self.plan.sim, argv)

    def companion_address_args(self, uav: int) -> list[str]:
        return ["--bind", self.plan.address(uav), "--sim-host", self.plan.sim_address]

    def sim_address_args(self, fleet_file: Path | None) -> list[str]:
        """With `serial`, the simulator reaches each companion at its pty bridge (the port
        plan's port on 10.79.0.i), never at its fleet-file address: everything it sends a
        companion goes down the serial line."""
        a = ["--bind", self.plan.sim_address]
        if self.serial:
            return a + ["--uav-host", f"{SERIAL_NET}.{{id}}"]
        a += ["--uav-host", f"{AIR_NET}.{{id}}"]
        return a if fleet_file is None else a + ["--fleet-file", str(fleet_file)]

    def ground_socket(self) -> Any:
        import socket

        return socket_in(self.plan.sim, socket.AF_INET, socket.SOCK_DGRAM)

    def autopilot_bridge(self, uav: int, autopilot_port: int, companion_port: int,
                         stats: Path) -> list[str] | None:
        """The command of companion `uav`'s pty bridge (None without `serial`): bound
        where the simulator sends the companion's traffic, sending to its autopilot."""
        if not self.serial:
            return None
        import sys

        return self.plan.exec_in(self.plan.companion(uav), [
            sys.executable, "-m", "fleettrack.ptybridge",
            "--to", f"udp:{self.plan.sim_address}:{autopilot_port}",
            "--bind", f"{self.plan.serial_address(uav)}:{companion_port}",
            "--stats", str(stats)])

    def autopilot_url(self, pty: str) -> str:
        return f"serial:{pty}:{SERIAL_BAUD}"

    def fleet(self, ports: PortPlan, n: int) -> FleetFile:
        """Each companion on its address and its port of `ports`, the recorder on the
        simulator's hub port."""
        return FleetFile({i: (self.plan.address(i), ports.companion(i)) for i in range(1, n + 1)},
                         (self.plan.sim_address, ports.hub))


@dataclass(frozen=True, slots=True)
class LinkCut:
    """One scheduled cut of the link i-j (or i -> j only), in simulated seconds."""

    i: int
    j: int
    start_s: float
    end_s: float
    both: bool = True


@dataclass
class CutSchedule:
    """A scenario's CN faults as link cuts, due by simulated time. Pure: `due(t_s)` says
    which cuts to make and which to lift now, each once."""

    cuts: tuple[LinkCut, ...]
    _in_force: set[LinkCut] = field(default_factory=set)

    @classmethod
    def of(cls, faults: Sequence[Any]) -> CutSchedule:
        """The CN faults (`type` "cn", two `uavs`, `direction` both or forward) of a
        scenario's fault list; the others are the simulator's to make."""
        return cls(tuple(LinkCut(f.uavs[0], f.uavs[1], f.start_s, f.end_s,
                                 f.direction == "both")
                         for f in faults if f.type == "cn" and len(f.uavs) == 2))

    def due(self, t_s: float) -> list[tuple[bool, LinkCut]]:
        """(True: cut it now / False: restore it now, the cut) for every change at `t_s`."""
        out = []
        for c in self.cuts:
            on = c.start_s <= t_s < c.end_s
            if on != (c in self._in_force):
                (self._in_force.add if on else self._in_force.discard)(c)
                out.append((on, c))
        return out


def stale_prefixes(names: Sequence[str]) -> list[str]:
    """The prefixes among namespace `names` whose creating process is gone."""
    out = set()
    for name in names:
        prefix = name.rpartition("-")[0]
        m = _PREFIX.match(prefix)
        if m and not _alive(int(m.group(1))):
            out.add(prefix)
    return sorted(out)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _run(argv: Sequence[str], check: bool = True) -> str:
    done = subprocess.run(list(argv), capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: {done.stderr.strip() or done.returncode}")
    return done.stdout


def namespaces() -> list[str]:
    """Every named network namespace on the machine."""
    return [line.split()[0] for line in _run(["ip", "netns", "list"]).splitlines()
            if line.strip()]


def namespace_pids(ns: str) -> list[int]:
    return [int(p) for p in _run(["ip", "netns", "pids", ns], check=False).split()
            if p.isdigit()]


def runs() -> dict[str, int]:
    """Every run's prefix on the machine -> how many companions its namespaces hold."""
    out: dict[str, int] = {}
    for name in namespaces():
        prefix, _, role = name.rpartition("-")
        if _PREFIX.match(prefix):
            out[prefix] = out.get(prefix, 0) + (1 if re.fullmatch(r"c\d+", role) else 0)
    return out


def running_plan(prefix: str) -> NetnsPlan:
    """The plan of a run on the machine (ValueError, one line, when there is none)."""
    n = runs().get(check_prefix(prefix))
    if not n:
        raise ValueError(f"no netns run {prefix} here (see `fleettrack netns list`)")
    return NetnsPlan(prefix, n)


def apply(commands: Sequence[Sequence[str]], undo: bool = False) -> None:
    """Run a fault's commands; undoing one that is not in force is no error."""
    for argv in commands:
        _run(argv, check=not undo)


def lift_loss(plan: NetnsPlan, i: int) -> None:
    """Remove every random-loss rule of the run from companion i's namespace."""
    ns = plan.companion(i)
    for line in _run(plan.exec_in(ns, ["iptables", "-w", "-S", "INPUT"])).splitlines():
        if "statistic" in line and plan.prefix in line and line.startswith("-A "):
            _run(plan.exec_in(ns, ["iptables", "-w", "-D", *_split(line[3:])]), check=False)


def _split(rule: str) -> list[str]:
    import shlex

    return shlex.split(rule)


def cleanup(prefix: str) -> list[str]:
    """Kill every process in the namespaces of `prefix` and delete them (their veths,
    bridge, iptables rules and qdiscs go with them). Idempotent; returns what it deleted."""
    check_prefix(prefix)
    mine = [ns for ns in namespaces() if ns.rpartition("-")[0] == prefix]
    for ns in mine:
        for pid in namespace_pids(ns):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    for ns in mine:
        for _ in range(50):  # a process just killed may hold it a moment
            if not namespace_pids(ns):
                break
            time.sleep(0.02)
        _run(["ip", "netns", "del", ns], check=False)
    return mine


def cleanup_stale() -> list[str]:
    """`cleanup` of every run whose creating process has died (a crashed test, say)."""
    gone: list[str] = []
    for prefix in stale_prefixes(namespaces()):
        gone += cleanup(prefix)
    return gone


def socket_in(ns: str, family: int, kind: int) -> Any:
    """A socket in namespace `ns`, made by a short-lived thread that entered it (setns
    moves the calling thread only), so the caller's own namespace never changes."""
    import ctypes
    import socket

    result: list[Any] = []

    def make() -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(NETNS_DIR / ns, os.O_RDONLY)
        try:
            if libc.setns(fd, _CLONE_NEWNET) != 0:
                result.append(OSError(ctypes.get_errno(), f"setns {ns}"))
                return
            result.append(socket.socket(family, kind))
        finally:
            os.close(fd)

    t = threading.Thread(target=make, name=f"setns-{ns}")
    t.start()
    t.join()
    if isinstance(result[0], OSError):
        raise result[0]
    return result[0]


@dataclass
class Netns:
    """A harness on this machine: `with Netns(NetnsPlan(new_prefix(), n)) as net: ...`.

    Builds the plan on entry; on exit (and in `close`, idempotent) kills what it
    started and runs `cleanup` of its prefix."""

    plan: NetnsPlan
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    _faults: dict[tuple[Any, ...], list[list[str]]] = field(default_factory=dict)

    def __enter__(self) -> Netns:
        why = unavailable()
        if why is not None:
            raise NetnsError(why)
        try:
            for ns in self.plan.namespaces:
                _run(["ip", "netns", "add", ns])
            for argv in self.plan.setup():
                _run(argv)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)
            for stream in (p.stdin, p.stdout, p.stderr):
                if stream is not None:
                    stream.close()
        cleanup(self.plan.prefix)

    def popen(self, ns: str, argv: Sequence[str], *, stdout: IO[Any] | int | None = None,
              stderr: IO[Any] | int | None = None,
              env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        """`argv` started inside namespace `ns`, stopped by `close` if still running."""
        p = subprocess.Popen(self.plan.exec_in(ns, argv), stdout=stdout, stderr=stderr,
                             env=env, start_new_session=True)
        self.procs.append(p)
        return p

    def run(self, ns: str, argv: Sequence[str], timeout_s: float = 30.0
            ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(self.plan.exec_in(ns, argv), capture_output=True, text=True,
                              timeout=timeout_s)

    # -- faults as network events
    def _apply(self, key: tuple[Any, ...], on: list[list[str]], off: list[list[str]]) -> None:
        if key in self._faults:
            return
        for argv in on:
            _run(argv)
        self._faults[key] = off

    def _lift(self, key: tuple[Any, ...]) -> None:
        for argv in self._faults.pop(key, []):
            _run(argv, check=False)

    def cut(self, i: int, j: int | None = None, both: bool = True) -> None:
        """Follower i cut off the air (j None), or the link i-j cut both ways (or, with
        `both` False, i -> j only)."""
        if j is None:
            self._apply(("cut", i), self.plan.link(i, up=False), self.plan.link(i, up=True))
        else:
            self._apply(("cut", i, j, both), self.plan.pair(i, j, cut=True, both=both),
                        self.plan.pair(i, j, cut=False, both=both))

    def restore(self, i: int, j: int | None = None, both: bool = True) -> None:
        self._lift(("cut", i) if j is None else ("cut", i, j, both))

    def loss(self, i: int, p: float | None) -> None:
        """Random loss p on what i receives over the air; None or 0 lifts it."""
        self._lift(("loss", i))
        if p:
            self._apply(("loss", i), self.plan.loss(i, p, on=True), self.plan.loss(i, p, on=False))

    def rate(self, i: int, bit_s: int | None) -> None:
        """i's sending rate into the air limited to `bit_s`; None lifts it."""
        self._lift(("rate", i))
        if bit_s is not None:
            self._apply(("rate", i), self.plan.rate(i, bit_s), self.plan.rate(i, None))

    def restore_all(self) -> None:
        for key in list(self._faults):
            self._lift(key)


def leftovers(prefix: str) -> dict[str, list[str]]:
    """What of a run is still on the machine: its namespaces, the processes in them, and
    root-namespace links or iptables rules that carry its names (there should be none)."""
    mine = [ns for ns in namespaces() if ns.rpartition("-")[0] == prefix]
    pids = [str(p) for ns in mine for p in namespace_pids(ns)]
    links = [ln for ln in _run(["ip", "-o", "link"]).splitlines() if prefix in ln]
    rules = [ln for ln in _run(["iptables-save"], check=False).splitlines() if prefix in ln]
    return {"namespaces": mine, "processes": pids, "root_links": links,
            "root_rules": rules}

