"""Start a whole fleet as real processes on one machine, and stop it cleanly.

Used by `fleettrack up` and by the integration tests: N companion processes
first (they wait for the simulator), then the ground/target simulator. The
simulator's ground-station output goes to the launcher, which reads the run's
progress from it and passes every datagram on to the user's ground station.

Before anything starts, `launch_checks.check_spec` checks every input the processes
would read and says what to fix in one line. Every child is told the launcher's pid
(`PARENT_PID_ENV`): it asks the kernel for SIGTERM when the launcher dies
(`fleettrack.runtime.die_with_parent`), so a launcher killed with -9 leaves no fleet
flying.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from fleettrack.fleetfile import FleetFile, loopback_fleet
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import MAX_BASE_PORT, PortPlan, check_fleet_size
from fleettrack.router import UdpRouter
from fleettrack.runtime import PARENT_PID_ENV, end_processes


def follower_wait_s(n: int) -> float:
    """How long the simulator waits for a fleet of `n` companions to come up (wall s).

    Each process spends about a second of CPU importing (numpy, filterpy and scipy, the
    dialect) before it binds its port and says hello; they all start at once, so on a
    2-core machine the last of 32 companions is up after some 20 s, longer when the
    machine is busy. The simulator starts as soon as all have joined: the wait only
    bounds how long a companion that never comes is waited for."""
    return 10.0 + 1.5 * n


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
"""What stops a process of the fleet (it leaves its vehicle safe first)."""


def stop_grace_s(n: int) -> float:
    """Wall seconds a fleet of `n` companions gets to exit on SIGTERM (stats written)."""
    return 2.5 + 0.1 * n


class Placement(Protocol):
    """Where a fleet's processes run and the addresses they use: one machine's loopback
    (`LOOPBACK`), or a namespace each (`fleettrack.netns.NetnsPlacement`)."""

    def companion_argv(self, uav: int, argv: list[str]) -> list[str]:
        """Companion `uav`'s command line, wrapped to run where it belongs."""
        ...

    def sim_argv(self, argv: list[str]) -> list[str]:
        ...

    def companion_address_args(self, uav: int) -> list[str]:
        """The addresses companion `uav` binds and reaches the simulator on."""
        ...

    def sim_address_args(self, fleet_file: Path | None) -> list[str]:
        """The addresses the simulator binds and reaches each companion on (with direct
        links, `fleet_file` is the companions' fleet file)."""
        ...

    def ground_socket(self) -> socket.socket:
        """An unbound UDP socket the simulator's ground output can reach on 127.0.0.1."""
        ...

    def autopilot_bridge(self, uav: int, autopilot_port: int, companion_port: int,
                         stats: Path) -> list[str] | None:
        """The command of a process that serves companion `uav`'s autopilot link as a pty
        (it prints ``pty PATH`` when serving), or None: the companion's own UDP link."""
        ...

    def autopilot_url(self, pty: str) -> str:
        """The companion's --autopilot for the bridge's pty."""
        ...

    def fleet(self, plan: PortPlan, n: int) -> FleetFile:
        """The fleet file of a direct-links fleet: each companion's and the recorder's
        address."""
        ...


@dataclass(frozen=True)
class Loopback:
    """Every process on this machine's loopback, as they are by default."""

    def companion_argv(self, uav: int, argv: list[str]) -> list[str]:
        return argv

    def sim_argv(self, argv: list[str]) -> list[str]:
        return argv

    def companion_address_args(self, uav: int) -> list[str]:
        return []

    def sim_address_args(self, fleet_file: Path | None) -> list[str]:
        return [] if fleet_file is None else ["--fleet-file", str(fleet_file)]

    def ground_socket(self) -> socket.socket:
        return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def autopilot_bridge(self, uav: int, autopilot_port: int, companion_port: int,
                         stats: Path) -> list[str] | None:
        return None

    def autopilot_url(self, pty: str) -> str:
        return f"serial:{pty}"

    def fleet(self, plan: PortPlan, n: int) -> FleetFile:
        return loopback_fleet(plan, n)


LOOPBACK = Loopback()


@dataclass(frozen=True)
class FleetSpec:
    scenario: Path
    n: int
    out_dir: Path
    speed: float = 10.0
    duration_s: float | None = None
    seed: int | None = None
    run: int = 0
    base_port: int = 15000
    gcs: tuple[str, int] | None = ("127.0.0.1", 14550)
    stations: int = 0
    """Ground-station ports the router binds (the plan's base + 1..stations): each station
    on one has its own streams and replies."""
    mqtt_url: str | None = None
    mqtt_credentials: Path | None = None
    """The broker's ``user:password`` file, handed to every process by its path (a password
    is never in a command line); None: the processes read the environment
    (`fleettrack.telemetry.credentials.resolve_credentials`), which they inherit."""
    mqtt_ca: Path | None = None
    """For an mqtts:// broker: the certificate the processes trust (None: the system's)."""
    fleet_name: str = "default"
    signing_key: Path | None = None
    lockstep: bool = True
    target_from: str | None = None
    target_sysid: int | None = None
    realtime: int = 0  # SCHED_FIFO priority of all the processes; 0: normal scheduling
    wait_followers_s: float | None = None
    """Wall seconds the simulator waits for every companion before it starts without the
    late ones; None: `follower_wait_s(n)`, which grows with the fleet."""
    extra_sim_args: tuple[str, ...] = ()
    extra_companion_args: tuple[str, ...] = ()
    placement: Placement = LOOPBACK
    """Where the processes run: loopback, or a network namespace each (`fleettrack.netns`)."""
    links: str = "hub"
    """How neighbour messages travel: "hub" (through the simulator) or "direct" (each
    companion to its neighbours, from the run's loopback fleet file, `fleet_file`)."""
    guidance: str = "setpoints"
    """How every companion flies its slot (`python -m companion --guidance`)."""

    @property
    def fleet_file(self) -> Path:
        return self.out_dir / "fleet.toml"

    @property
    def plan(self) -> PortPlan:
        return PortPlan(self.base_port, self.stations)

    @property
    def join_wait_s(self) -> float:
        return self.wait_followers_s if self.wait_followers_s is not None else (
            follower_wait_s(self.n))

    def companion_args(self, uav: int) -> list[str]:
        a = [sys.executable, "-m", "companion", "--id", str(uav), "--scenario", str(self.scenario),
             "--base-port", str(self.base_port),
             "--stats", str(self.out_dir / f"uav{uav}-stats.json")]
        a += self.placement.companion_address_args(uav)
        a += self._mqtt_args()
        if self.signing_key:
            a += ["--signing-key", str(self.signing_key)]
        if self.realtime:
            a += ["--realtime", str(self.realtime)]
        if self.links == "direct":
            a += ["--links", "direct", "--fleet-file", str(self.fleet_file)]
        if self.guidance != "setpoints":
            a += ["--guidance", self.guidance]
        return a + list(self.extra_companion_args)

    def _mqtt_args(self) -> list[str]:
        if not self.mqtt_url:
            return []
        a = ["--mqtt", self.mqtt_url, "--fleet", self.fleet_name]
        if self.mqtt_credentials is not None:
            a += ["--mqtt-credentials", str(self.mqtt_credentials)]
        if self.mqtt_ca is not None:
            a += ["--mqtt-ca", str(self.mqtt_ca)]
        return a

    def sim_args(self, gcs_port: int) -> list[str]:
        a = [sys.executable, "-m", "sim", "--scenario", str(self.scenario), "--speed",
             str(self.speed), "--base-port", str(self.base_port), "--out", str(self.out_dir),
             "--run", str(self.run), "--gcs", f"udp:127.0.0.1:{gcs_port}",
             "--wait-followers", f"{self.join_wait_s:g}"]
        a += self.placement.sim_address_args(self.fleet_file if self.links == "direct" else None)
        if self.duration_s is not None:
            a += ["--duration", str(self.duration_s)]
        if self.seed is not None:
            a += ["--seed", str(self.seed)]
        a += self._mqtt_args()
        if self.signing_key:
            a += ["--signing-key", str(self.signing_key)]
        if not self.lockstep:
            a.append("--no-lockstep")
        if self.links == "direct":
            a += ["--links", "direct"]
        if self.realtime:
            a += ["--realtime", str(self.realtime)]
        if self.target_from:
            a += ["--target-from", self.target_from]
            if self.target_sysid is not None:
                a += ["--target-sysid", str(self.target_sysid)]
        return a + list(self.extra_sim_args)


def precompile() -> None:
    """Byte-compile the project once, so nine processes do not each compile it at start.

    (The generated dialect is 1.8 MB of Python; with PYTHONDONTWRITEBYTECODE set,
    as on some CI machines, every process would otherwise compile it again.)
    """
    import compileall

    root = Path(__file__).resolve().parents[1]
    for pkg in ("fleettrack", "companion", "sim"):
        compileall.compile_dir(str(root / pkg), quiet=2)


def ephemeral_ports() -> range:
    """The ports the kernel gives a socket bound to port 0, or one that sends unbound
    (Linux's ip_local_port_range; elsewhere IANA's dynamic range)."""
    try:
        low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        low, high = 49152, 65535
    return range(low, high + 1)


def free_base_port(n: int, start: int = 20000, stop: int | None = None,
                   avoid: Collection[int] = (), stations: int = 0) -> int:
    """A base port whose whole plan (hub, autopilots, companions) is free on 127.0.0.1 and
    holds none of the ports in `avoid` (the ground-station output's, say).

    By default (`stop` None) the plan lies below the kernel's ephemeral ports, where
    nothing takes a port of it between this check and the fleet's binds: a socket
    bound to port 0 (a ground station, a test's listener) once took the port the
    simulator was about to bind. Where no plan fits below them, bases go up to 60000."""
    check_fleet_size(n, "fleet.uavs")
    span = PortPlan(start).top(n) - start
    # Bases on a grid as wide as the plan (100 ports up to 9 followers, 500 beyond), so two
    # launchers looking at the same moment never pick overlapping plans of one size.
    step = span // 100 * 100 + 100
    if stop is None:
        below = ephemeral_ports().start - span
        stop = below if below - start >= step else 60000
    slots = max(1, (min(stop, MAX_BASE_PORT + 1) - start) // step)
    first = os.getpid() % slots  # launchers in other processes start elsewhere
    for slot in range(slots):
        base = start + (first + slot) % slots * step
        plan = PortPlan(base, stations)
        ports = list(plan.ports(n))
        if not set(ports).isdisjoint(avoid):
            continue
        socks = []
        try:
            for p in ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError("no free UDP port range found")


@dataclass
class Fleet:
    """A running fleet: its processes and the launcher's ground-station tap."""

    spec: FleetSpec
    companions: dict[int, subprocess.Popen] = field(default_factory=dict)
    bridges: dict[int, tuple[subprocess.Popen, str]] = field(default_factory=dict)
    """Companion -> its autopilot link's bridge process and pty, where the placement has
    one; it outlives a companion killed and restarted, as a cable does."""
    sim: subprocess.Popen | None = None
    tap: socket.socket | None = None
    router: UdpRouter | None = None
    sim_time_s: float = 0.0
    _codec: mc.Codec = field(default_factory=lambda: mc.Codec(ids.GROUND_SYSTEM, 191))
    _logs: list = field(default_factory=list)

    def _popen(self, args: Sequence[str], log_name: str) -> subprocess.Popen:
        log = open(self.spec.out_dir / log_name, "wb")  # noqa: SIM115 - closed in stop()
        self._logs.append(log)
        env = dict(os.environ)
        env[PARENT_PID_ENV] = str(os.getpid())  # the child dies with us (die_with_parent)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)

    def _bridge(self, uav: int) -> str | None:
        """Companion `uav`'s autopilot pty, its bridge started first if needed (None: the
        placement has none)."""
        if uav in self.bridges and self.bridges[uav][0].poll() is None:
            return self.bridges[uav][1]
        plan = self.spec.plan
        argv = self.spec.placement.autopilot_bridge(
            uav, plan.autopilot(uav), plan.companion(uav),
            self.spec.out_dir / f"uav{uav}-serial-stats.json")
        if argv is None:
            return None
        env = dict(os.environ)
        env[PARENT_PID_ENV] = str(os.getpid())
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get(
            "PYTHONPATH", "")
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                             env=env, start_new_session=True, text=True)
        assert p.stdout is not None
        line = p.stdout.readline().split()  # "pty /dev/pts/N" once it serves
        p.stdout.close()
        if len(line) != 2 or line[0] != "pty":
            p.kill()
            p.wait()
            raise OSError(f"UAV-{uav}'s autopilot pty bridge did not start")
        self.bridges[uav] = (p, line[1])
        return line[1]

    def start_companion(self, uav: int) -> subprocess.Popen:
        args = self.spec.companion_args(uav)
        pty = self._bridge(uav)
        if pty is not None:
            args += ["--autopilot", self.spec.placement.autopilot_url(pty)]
        # started with SIGTERM/SIGINT blocked (the mask is inherited): a stop that comes
        # while Python starts stays pending until the companion can land its vehicle
        held = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            p = self._popen(self.spec.placement.companion_argv(uav, args), f"uav{uav}.log")
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
        self.companions[uav] = p
        return p

    def start(self, uavs: Sequence[int] | None = None, start_sim: bool = True) -> None:
        self.spec.out_dir.mkdir(parents=True, exist_ok=True)
        if self.spec.links == "direct":  # the companions' addresses: where they are placed
            from fleettrack.fleetfile import fleet_text

            self.spec.fleet_file.write_text(fleet_text(self.spec.placement.fleet(
                self.spec.plan, self.spec.n)))
        precompile()
        self.tap = self.spec.placement.ground_socket()
        self.tap.bind(("127.0.0.1", 0))
        self.tap.setblocking(False)
        from fleettrack.runtime import load_signing_key
        key = load_signing_key(str(self.spec.signing_key) if self.spec.signing_key else None)
        # two-way ground link (fleettrack/router.py), signed as the fleet is
        self.router = UdpRouter(self.tap, [self.spec.gcs] if self.spec.gcs is not None else [],
                                signing_key=key, station_ports=self.spec.plan.station_ports)
        self.router.start()
        for i in uavs if uavs is not None else range(1, self.spec.n + 1):
            self.start_companion(i)
        if start_sim:
            self.start_sim()

    def start_sim(self) -> None:
        assert self.tap is not None
        if self.router is not None:
            self.router.sim_time_s = 0.0  # a new simulator's clock starts at 0
        self.sim = self._popen(
            self.spec.placement.sim_argv(self.spec.sim_args(self.tap.getsockname()[1])),
            "sim.log")

    def poll_tap(self) -> None:
        """Read the simulator's ground-station output: progress, and pass it on."""
        if self.tap is None:
            return
        if self.router is not None:
            self.sim_time_s = self.router.sim_time_s
            return
        while True:
            try:
                data = self.tap.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self.spec.gcs is not None:
                with contextlib.suppress(OSError):
                    self.tap.sendto(data, self.spec.gcs)
            for m in self._codec.decode(data):
                if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == ids.TARGET_SYSTEM:
                    self.sim_time_s = max(self.sim_time_s, m.time_boot_ms / 1000.0)

    def wait(self, on_progress: Callable[[float], None] | None = None,
             timeout_s: float | None = None,
             should_stop: Callable[[], bool] = lambda: False) -> int:
        """Wait for the simulator to finish its run; returns its exit code (None's stand-in,
        -1, when `should_stop` said to stop first)."""
        assert self.sim is not None
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self.sim.poll() is None:
            if should_stop():
                return -1
            self.poll_tap()
            if on_progress is not None:
                on_progress(self.sim_time_s)
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError("the simulator did not finish in time")
            time.sleep(0.05)
        self.poll_tap()
        return int(self.sim.returncode)

    def sim_error(self) -> str | None:
        """The simulator's own one-line error (the last `error: ...` line of sim.log, without
        the prefix) when it exited with a failure, else None: what to show instead of what
        its missing or empty tlog would say."""
        return self._error_line(self.sim, "sim.log")

    def companion_errors(self) -> dict[int, str]:
        """Each companion that exited with a failure and said why (its `error: ...` line)."""
        out = {}
        for uav, proc in sorted(self.companions.items()):
            line = self._error_line(proc, f"uav{uav}.log")
            if line is not None:
                out[uav] = line
        return out

    def _error_line(self, proc: subprocess.Popen | None, log_name: str) -> str | None:
        if proc is None or proc.poll() in (None, 0):
            return None
        try:
            text = (self.spec.out_dir / log_name).read_text(errors="replace")
        except OSError:
            return None
        lines = [ln[len("error:"):].strip() for ln in text.splitlines()
                 if ln.startswith("error:")]
        return lines[-1] if lines else None

    def kill_companion(self, uav: int, sig: int = signal.SIGKILL) -> None:
        p = self.companions[uav]
        p.send_signal(sig)
        p.wait(timeout=5)

    def stop(self, grace_s: float = 5.0,
             abort: Callable[[], bool] = lambda: False) -> dict[str, int | None]:
        """SIGTERM everything still running, SIGKILL what outlives the grace period (or
        everything left, at once, when `abort()` becomes true meanwhile).

        The default grace is long: a companion whose simulator has been gone for a while
        takes 2.5-4 s to exit on SIGTERM (measured on a loaded 2-core machine)."""
        procs = {f"uav{i}": p for i, p in self.companions.items()}
        if self.sim is not None:
            procs["sim"] = self.sim
        for p in procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes: dict[str, int | None] = {}
        for name, p in procs.items():
            while p.poll() is None and time.monotonic() < deadline and not abort():
                time.sleep(0.01)
            if p.poll() is None:
                p.kill()
            codes[name] = p.wait()
        # the serial lines, once no one is on them
        end_processes([bridge for bridge, _ in self.bridges.values()], grace_s=2.0)
        for log in self._logs:
            log.close()
        if self.router is not None:
            self.router.stop()
            # what the ground link took and refused, beside the other processes' stats
            with contextlib.suppress(OSError):
                (self.spec.out_dir / "router-stats.json").write_text(
                    json.dumps(self.router.stats(), indent=2) + "\n")
            self.router = None
        if self.tap is not None:
            self.tap.close()
            self.tap = None
        return codes
