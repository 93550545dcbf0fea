"""`fleettrack up`: the fleet on loopback (N companions and the simulator: nine processes
for the paper's eight followers, up to 100), with progress and a score at the end.

Every input is checked before any process starts (`launch_checks.check_spec`): a bad
number, a fleet beyond 99 followers, a port plan outside 1024..65535 or holding the
ground station's port or a port in use, a busy `--web` port, a key, broker URL or target
capture is a one-line error, exit 2, and the capture's warnings are shown here, not
only in sim.log. A port taken after the check (a race with another fleet) is the
simulator's own one-line error, shown here, and a companion's is a warning naming it.
SIGTERM, SIGINT and SIGHUP stop the fleet cleanly: every process is
asked to stop (the simulator closes its tlog and writes its stats, companions theirs),
the score of what was flown is printed, and the exit code is 128 + the signal's number.
A second signal while stopping kills what is left at once. With `--web` the live view
serves before anything flies (else exit 2 with its error) and dies with the launcher,
even with its kill -9.

MQTT: the embedded broker takes only the run's users (`fleet`, `viewer`), with random
passwords made for the run in RUN/mqtt/*.cred (0600), and optionally TLS
(`--mqtt-tls-cert/--mqtt-tls-key`); an external broker's credentials come from
`--mqtt-credentials FILE` or the environment. The processes get the file's path or
inherit the environment: no password is ever in a command line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import time
from pathlib import Path
from types import FrameType
from typing import Any

from fleettrack.runtime import REALTIME_PRIORITY, end_processes, parse_priority, realtime_permitted

from .options import add_scenario_argument, scenario_path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_argument(parser)
    parser.add_argument("--speed", type=float, default=10.0,
                        help="simulation speed factor (default 10); a ground station's "
                        "actions are stretched by it too: 3 s of LOITER at --speed 10 is 30 "
                        "simulated seconds. Fly at --speed 1 to command vehicles by hand")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds (default: the scenario's)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="run directory for tlog, logs and score "
                        "(default runs/<scenario>-<time>)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    parser.add_argument("--run", type=int, default=0, help="Monte Carlo run index to fly")
    parser.add_argument("--base-port", type=int, default=None,
                        help="base UDP port of the fleet's plan: base, the station ports "
                        "base+1..N (--gcs-stations), base+11..19 and "
                        "base+21..29 for followers 1..9, base+210..299 and base+410..499 for "
                        "10..99 (default: a free range)")
    parser.add_argument("--gcs", default="udp:127.0.0.1:14550",
                        help="ground-station output, udp:HOST:PORT or 'none' "
                        "(default udp:127.0.0.1:14550: QGroundControl, MAVProxy)")
    parser.add_argument("--gcs-stations", type=int, default=2, metavar="N",
                        help="ground-station ports of the router, base+1..base+N (0..9, "
                        "default 2), printed at start: each station that sends to one has its "
                        "own stream rates and replies, as on SITL's links")
    parser.add_argument("--mqtt", default=None, metavar="URL",
                        help="external MQTT broker, mqtt://host:port; 'none' for no MQTT "
                        "(default: an embedded broker on loopback, which takes only the run's "
                        "users: their passwords are in RUN/mqtt/fleet.cred and viewer.cred)")
    parser.add_argument("--mqtt-credentials", default=None, metavar="FILE",
                        help="the external broker's user:password, a file of mode 0600 (or "
                        "$FLEETTRACK_MQTT_USERNAME and $FLEETTRACK_MQTT_PASSWORD); handed to "
                        "every process by path, never on a command line")
    parser.add_argument("--mqtt-ca", default=None, metavar="PEM",
                        help="the certificate (authority) every process trusts for an mqtts:// "
                        "broker (default: the system's; with --mqtt-tls-cert: that certificate)")
    parser.add_argument("--mqtt-tls-cert", default=None, metavar="PEM",
                        help="serve the embedded broker over TLS (mqtts://) with this "
                        "certificate, which must name 127.0.0.1 (subjectAltName IP:127.0.0.1)")
    parser.add_argument("--mqtt-tls-key", default=None, metavar="PEM",
                        help="the private key of --mqtt-tls-cert")
    parser.add_argument("--fleet", default="default", help="fleet name on MQTT")
    parser.add_argument("--signing-key", default=None, metavar="FILE",
                        help="MAVLink 2 signing key for every link")
    parser.add_argument("--no-lockstep", action="store_true",
                        help="free-running simulator clock (default: lockstep)")
    parser.add_argument("--links", choices=("hub", "direct"), default="hub",
                        help="neighbour links: hub (default: through the simulator, which "
                        "emulates loss, latency and CN faults) or direct (each companion "
                        "sends to its neighbours itself, from the run's fleet.toml; "
                        "docs/direct-links.md)")
    parser.add_argument("--guidance", choices=("setpoints", "follow"), default="setpoints",
                        help="how every companion flies its slot: setpoints (default: "
                        "SET_POSITION_TARGET every step in GUIDED) or follow (the fused "
                        "estimate as FOLLOW_TARGET at the step rate, the slot as FOLL_OFS_*, "
                        "in ArduCopter's FOLLOW mode; docs/follow-mode.md)")
    parser.add_argument("--target-from", default=None, metavar="TLOG",
                        help="fly a real capture's position stream as the target")
    parser.add_argument("--target-sysid", type=int, default=None,
                        help="system id of the position stream in --target-from")
    parser.add_argument("--realtime", default="auto", metavar="PRIO|auto|off",
                        help="real-time (SCHED_FIFO) scheduling of the fleet's processes: a "
                        "priority 1..99, 'off', or 'auto' (default: priority "
                        f"{REALTIME_PRIORITY} where permitted, i.e. as root, with CAP_SYS_NICE "
                        "or a real-time limit, `ulimit -r`; otherwise off). It runs each "
                        "process's step to completion: on a small machine the fleet is then "
                        "faster and its latency tail much shorter")
    parser.add_argument("--web", nargs="?", type=int, const=8080, default=None, metavar="PORT",
                        help="serve the live view in a browser beside the fleet, on "
                        "http://127.0.0.1:PORT/ (default port 8080; see `fleettrack web`)")
    parser.add_argument("--netns", action="store_true",
                        help="fly each companion in a network namespace of its own, on a "
                        "bridge, with direct links, the simulator in another (root only; "
                        "docs/netns.md): no MQTT, no extra station ports; the ground output "
                        "still reaches --gcs")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def realtime_priority(value: str) -> int:
    """--realtime: 'auto' (the default priority where permitted), 'off', or 1..99."""
    text = value.strip().lower()
    if text == "off":
        return 0
    if text == "auto":
        return REALTIME_PRIORITY if realtime_permitted() else 0
    try:
        return parse_priority(text)
    except ValueError as exc:
        raise ValueError(f"--realtime: {exc} (or 'auto', 'off')") from None


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class _Stop:
    """The stop signals, caught: the first asks the fleet to stop, a second one while
    stopping makes `Fleet.stop` kill at once (no grace)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.again = False
        self._saved: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None:
            self.again = True
        else:
            self.signum = signum

    def install(self) -> None:
        for sig in STOP_SIGNALS:
            with contextlib.suppress(ValueError):  # not the main thread: cannot catch
                self._saved[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)
        self._saved.clear()


def run(args: argparse.Namespace) -> int:
    from fleettrack.launcher import Fleet, stop_grace_s
    from fleettrack.runtime import PARENT_PID_ENV
    from fleettrack.scenario import ScenarioError

    from . import console

    started = time.monotonic()
    try:
        scenario, gcs, realtime, tls = _checked_flags(args)
        out = Path(args.out or f"runs/{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}")
        spec, capture_warnings = _checked_spec(args, scenario, gcs, realtime, out)
    except (ScenarioError, ValueError) as exc:
        console.error(str(exc))
        return 2
    duration = args.duration if args.duration is not None else scenario.duration_s
    embedded = args.mqtt is None  # not "none" either: the run brings its own broker
    for text in capture_warnings:
        console.warn(text)
    checked_s = time.monotonic() - started
    # the broker and the web view, too, die with us (for this run only: `up` may run inside
    # another program, a test, whose later children must not inherit it)
    saved_parent = os.environ.get(PARENT_PID_ENV)
    os.environ[PARENT_PID_ENV] = str(os.getpid())
    broker = None
    if embedded:
        broker, spec = _embedded_broker(args, spec, out, tls)
    mqtt_url = spec.mqtt_url
    net = cuts = None
    if args.netns:
        try:
            net, cuts, spec = _enter_netns(scenario, spec)
        except ValueError as exc:
            console.error(str(exc))
            return 2
    fleet = Fleet(spec)
    _announce(args, scenario, spec, out, duration, broker is not None, realtime, gcs)
    stop = _Stop()
    stop.install()
    code = 1
    web = None
    web_error = None
    try:
        if args.web is not None and mqtt_url:
            web, web_error = _start_web(args, spec, mqtt_url, out, stop)
        if web_error is None:
            fleet.start()
        if web_error is None and not stop():
            with console.progress("fleet", quiet=args.quiet) as bar:
                def progress(t: float) -> None:
                    bar.update("flying", int(t * 10), int(duration * 10))
                    if net is not None and cuts is not None:  # CN faults, as iptables cuts
                        for on, c in cuts.due(t):
                            (net.cut if on else net.restore)(c.i, c.j, c.both)

                code = fleet.wait(progress, should_stop=stop)
    except KeyboardInterrupt:  # a Ctrl-C before the handler was in place
        stop.signum = stop.signum or signal.SIGINT
    finally:
        if stop.signum is not None:
            console.warn(f"{signal.Signals(stop.signum).name}: stopping the fleet "
                         "(a second signal kills it at once)")
        codes = fleet.stop(grace_s=stop_grace_s(scenario.n_uavs), abort=lambda: stop.again)
        if web is not None:
            end_processes([web], grace_s=5.0)
        if broker is not None:
            broker.stop()
        if net is not None:
            net.close()
        stop.restore()
        if saved_parent is None:
            os.environ.pop(PARENT_PID_ENV, None)
        else:
            os.environ[PARENT_PID_ENV] = saved_parent
    if web_error is not None:
        console.error(web_error)
        return 2
    wall = time.monotonic() - started
    (out / "processes.json").write_text(json.dumps(
        {"exit_codes": codes, "wall_s": wall, "checked_s": checked_s,
         "signal": signal.Signals(stop.signum).name if stop.signum else None},
        indent=2) + "\n")
    return _score(out, fleet, stop.signum, code, wall, duration)


def _checked_flags(args: argparse.Namespace) -> tuple[Any, Any, int, tuple[str, str] | None]:
    """The flags checked before anything starts: (scenario, ground output, real-time
    priority, the embedded broker's TLS pair); ValueError, one line, for a bad one."""
    from fleettrack.launch_checks import check_positive
    from fleettrack.ports import MAX_STATIONS, parse_udp
    from fleettrack.scenario import load_scenario
    from fleettrack.scenario.checks import check_flight

    args.scenario = scenario_path(args, "up")
    scenario = load_scenario(args.scenario)
    check_positive("--duration", args.duration)
    check_flight(scenario, args.duration)  # as python -m sim and -m companion check it
    from companion.guidance import check_fleet

    check_fleet(args.guidance, scenario.n_uavs, scenario.radius_m, scenario.dt_s)
    gcs = None if args.gcs.lower() == "none" else parse_udp(args.gcs, "--gcs")
    check_positive("--speed", args.speed, allow_none=False)
    if not 0 <= args.gcs_stations <= MAX_STATIONS:
        raise ValueError(f"--gcs-stations must be 0..{MAX_STATIONS} (ports base+1.."
                         f"base+{MAX_STATIONS}), got {args.gcs_stations}")
    realtime = realtime_priority(args.realtime)
    if args.netns:
        from fleettrack.netns import unavailable

        why = unavailable() or (
            "--netns flies without MQTT: pass no --mqtt, --web or --mqtt-tls-cert"
            if args.web is not None or args.mqtt_tls_cert is not None
            or (args.mqtt is not None and args.mqtt.lower() != "none") else None)
        if why is not None:
            raise ValueError(f"--netns: {why}")
        args.mqtt, args.gcs_stations = "none", 0
    if args.web is not None and not (0 <= args.web <= 65535 and args.mqtt != "none"):
        raise ValueError("--web needs MQTT (not --mqtt none) and a port 0..65535, "
                         f"got port {args.web}")
    if args.mqtt_credentials is not None and args.mqtt is None:
        raise ValueError("--mqtt-credentials is for an external --mqtt broker: the embedded "
                         "one makes the run's own (RUN/mqtt/fleet.cred)")
    tls = None
    if args.mqtt_tls_cert is not None or args.mqtt_tls_key is not None:
        from fleettrack.telemetry.broker import check_tls_pair

        if args.mqtt is not None:
            raise ValueError("--mqtt-tls-cert/--mqtt-tls-key are for the embedded broker; "
                             "an external one has its own certificate (--mqtt mqtts://...)")
        if args.mqtt_tls_cert is None or args.mqtt_tls_key is None:
            raise ValueError("--mqtt-tls-cert and --mqtt-tls-key go together")
        check_tls_pair(args.mqtt_tls_cert, args.mqtt_tls_key)
        tls = (args.mqtt_tls_cert, args.mqtt_tls_key)
    return scenario, gcs, realtime, tls


def _checked_spec(args: argparse.Namespace, scenario: Any, gcs: Any, realtime: int,
                  out: Path) -> tuple[Any, list[str]]:
    """The fleet's `FleetSpec`, its ports chosen (a free range without --base-port) and
    every input checked (`check_spec`): (spec, the target capture's warnings)."""
    from dataclasses import replace

    from fleettrack.launch_checks import check_ports_free, check_spec, check_tcp_port_free
    from fleettrack.launcher import FleetSpec, free_base_port
    from fleettrack.ports import PortPlan

    mqtt_url = args.mqtt
    if mqtt_url is not None and mqtt_url.lower() == "none":
        mqtt_url = None
    spec = FleetSpec(
        scenario=Path(args.scenario), n=scenario.n_uavs, out_dir=out, speed=args.speed,
        duration_s=args.duration, seed=args.seed, run=args.run,
        base_port=args.base_port or 15000, gcs=gcs, stations=args.gcs_stations,
        mqtt_url=mqtt_url, fleet_name=args.fleet,
        mqtt_credentials=Path(args.mqtt_credentials) if args.mqtt_credentials else None,
        mqtt_ca=Path(args.mqtt_ca) if args.mqtt_ca else None,
        signing_key=Path(args.signing_key) if args.signing_key else None,
        lockstep=not args.no_lockstep, target_from=args.target_from,
        target_sysid=args.target_sysid, realtime=realtime, links=args.links,
        guidance=args.guidance,
    )
    try:
        if args.base_port is None:  # a free range (without the ground station's port)
            spec = replace(spec, base_port=free_base_port(
                scenario.n_uavs, avoid=() if gcs is None else (gcs[1],),
                stations=args.gcs_stations))
        capture_warnings = check_spec(spec, scenario)
        if args.base_port is not None:
            check_ports_free(PortPlan(args.base_port, args.gcs_stations), scenario.n_uavs)
        if args.web is not None:  # another fleet's view would answer on our URL
            check_tcp_port_free("--web", args.web)
    except OSError as exc:
        raise ValueError(f"{exc}; pass a --base-port") from None
    return spec, capture_warnings


def _embedded_broker(args: argparse.Namespace, spec: Any, out: Path,
                     tls: tuple[str, str] | None) -> tuple[Any, Any]:
    """(the run's own MQTT broker, the spec pointed at it), or (None, the spec without
    MQTT) when it cannot start: MQTT is the ground's view, never required."""
    from dataclasses import replace

    from . import console

    try:
        from fleettrack.telemetry.broker import create_broker_access, start_embedded_broker

        # the run's users, passwords per run in 0600 files: the processes get the path
        access = create_broker_access(out / "mqtt", args.fleet)
        broker = start_embedded_broker(access=access, tls=tls)
        spec = replace(spec, mqtt_url=broker.url,
                       mqtt_credentials=access.fleet_credentials_file)
        if tls is not None and spec.mqtt_ca is None:  # a self-signed one, say
            spec = replace(spec, mqtt_ca=Path(tls[0]))
        return broker, spec
    except Exception as exc:  # noqa: BLE001 - MQTT is the ground's view, never required
        console.warn(f"no embedded MQTT broker ({exc}); running without MQTT")
        return None, replace(spec, mqtt_url=None)


def _enter_netns(scenario: Any, spec: Any) -> tuple[Any, Any, Any]:
    """The run's network namespaces, made: (the harness, the scenario's cuts as a
    schedule, the spec placed in them); ValueError, one line, when they cannot be."""
    from dataclasses import replace

    from fleettrack.netns import (
        CutSchedule,
        Netns,
        NetnsError,
        NetnsPlacement,
        NetnsPlan,
        cleanup_stale,
        new_prefix,
    )

    from . import console

    for ns in cleanup_stale():  # what crashed runs left (their launcher is gone)
        console.warn(f"removed {ns}, left by a run whose launcher is gone")
    net = Netns(NetnsPlan(new_prefix(), scenario.n_uavs))
    cuts = CutSchedule.of(scenario.faults)
    try:
        net.__enter__()
    except NetnsError as exc:
        raise ValueError(f"--netns: {exc}") from None
    spec = replace(spec, placement=NetnsPlacement(net.plan), links="direct")
    console.note(f"network namespaces {net.plan.prefix}-*: companion i at "
                 f"{net.plan.address(1)[:-1]}i, the simulator at {net.plan.sim_address} "
                 f"(after a crash: fleettrack netns cleanup {net.plan.prefix})")
    return net, cuts, spec


def _announce(args: argparse.Namespace, scenario: Any, spec: Any, out: Path, duration: float,
              embedded: bool, realtime: int, gcs: Any) -> None:
    """What is about to fly, and where its outputs and ground stations are."""
    from . import console

    mqtt_url = spec.mqtt_url
    console.note(f"fleet of {scenario.n_uavs} + simulator, {scenario.name}, x{args.speed:g}, "
                 f"{duration:g} s simulated; run directory {out}"
                 + (f"; MQTT {mqtt_url}" if mqtt_url else "")
                 + (f" (users: {out}/mqtt/fleet.cred, read-only {out}/mqtt/viewer.cred)"
                    if embedded else "")
                 + (f"; real-time SCHED_FIFO {realtime}" if realtime else "; normal scheduling"))
    console.budget_line(scenario)
    if gcs is not None:
        console.note(f"ground output udp:{gcs[0]}:{gcs[1]} (a station listening there)")
    for k, port in enumerate(spec.plan.station_ports, 1):
        console.note(f"ground station {k}: udp:127.0.0.1:{port} (its own streams and replies)")


def _start_web(args: argparse.Namespace, spec: Any, mqtt_url: str, out: Path,
               stop: _Stop) -> tuple[Any, str | None]:
    """The live view, serving before anything flies: (its process, None), or (its
    process, why it did not start: the port may have been taken since the check)."""
    from . import console
    from .web import spawn, wait_serving

    out.mkdir(parents=True, exist_ok=True)
    web = spawn(mqtt_url, args.fleet, args.web, out / "web.log",
                credentials_file=spec.mqtt_credentials, ca_file=spec.mqtt_ca)
    url = None
    try:
        url = wait_serving(web, out / "web.log", should_stop=stop)
    except ValueError as exc:
        return web, f"--web {args.web}: the live view did not start: {exc}"
    if url is not None:
        console.note(f"live view: {url} (log {out}/web.log)")
    return web, None


def _score(out: Path, fleet: Any, signum: int | None, code: int, wall: float,
           duration: float) -> int:
    """The run scored from its tlog and printed (score.json), what went wrong said; the
    exit code: 0, 1 (the simulator failed), or 128 + the stop signal's number."""
    import warnings

    from fleettrack.evaluation.mtrun import load_targets_run, recorded_scenario, score_targets_run
    from fleettrack.evaluation.runlog import RunLogError, load_run, score_run

    from . import console

    failed = 128 + signum if signum is not None else 1
    tlog = out / "run.tlog"
    # a simulator that failed before its run (a port taken since the check): its own words,
    # not what its missing or empty tlog would say
    sim_error = fleet.sim_error()
    for uav, line in fleet.companion_errors().items():  # flown without it: say why
        console.warn(f"UAV-{uav}: {line} (log {out}/uav{uav}.log)")
    if not tlog.exists():
        console.error(f"simulator: {sim_error} (log {out}/sim.log)" if sim_error
                      else f"no tlog was written; see {out}/sim.log")
        return failed
    try:
        if recorded_scenario(tlog).targets is not None:  # many targets: GOSPA, track ids
            summary = score_targets_run(load_targets_run(tlog))
            (out / "score.json").write_text(json.dumps(summary, indent=2) + "\n")
            console.print_targets_run(summary)
            return 0 if signum is None and sim_error is None else failed
        with warnings.catch_warnings():  # a run stopped early has an empty scoring window
            warnings.simplefilter("ignore", RuntimeWarning)
            summary = score_run(load_run(tlog))
    except RunLogError as exc:
        if sim_error is not None:
            console.error(f"simulator: {sim_error} (log {out}/sim.log)")
        else:
            console.error(f"{exc} (the run was stopped before its first step)" if signum
                          else str(exc))
        return failed
    summary["wall_s"] = wall
    if signum is not None:
        summary["stopped_by"] = signal.Signals(signum).name
    (out / "score.json").write_text(json.dumps(summary, indent=2) + "\n")
    console.print_summary(summary)
    if signum is not None:
        lo, flown = summary["score_window_s"]
        console.warn(f"stopped by {signal.Signals(signum).name} after {flown:g} s of "
                     f"{duration:g} s: the score above is of what was flown"
                     + (f" (scoring starts at {lo:g} s: nothing scored yet)" if flown < lo
                        else ""))
        return failed
    if code != 0:  # the simulator died: the table above is of what it flew; say why
        console.error(f"the simulator exited with code {code}: {_last_line(out / 'sim.log')} "
                      f"(see {out}/sim.log)")
        return 1
    console.note(f"run directory: {out} (run.tlog, score.json, logs)")
    return 0


def _last_line(log: Path, tail_bytes: int = 4096) -> str:
    """The last non-empty line of a process's log (its error, after a traceback)."""
    try:
        with log.open("rb") as f:
            f.seek(max(0, log.stat().st_size - tail_bytes))
            lines = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return "no log"
    return next((ln.strip() for ln in reversed(lines) if ln.strip()), "empty log")

