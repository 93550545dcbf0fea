"""`fleettrack up`: the nine-process fleet on loopback, with progress and a score at the end."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from fleettrack.runtime import REALTIME_PRIORITY, parse_priority, realtime_permitted


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file")
    parser.add_argument("--speed", type=float, default=10.0,
                        help="simulation speed factor (default 10)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds (default: the scenario's)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="run directory for tlog, logs and score "
                        "(default runs/<scenario>-<time>)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    parser.add_argument("--run", type=int, default=0, help="Monte Carlo run index to fly")
    parser.add_argument("--base-port", type=int, default=None,
                        help="base UDP port (default: a free range)")
    parser.add_argument("--gcs", default="udp:127.0.0.1:14550",
                        help="ground-station output, udp:HOST:PORT or 'none' "
                        "(default udp:127.0.0.1:14550: QGroundControl, MAVProxy)")
    parser.add_argument("--mqtt", default=None, metavar="URL",
                        help="external MQTT broker, mqtt://[user:pass@]host:port; 'none' for no "
                        "MQTT (default: an embedded broker on loopback)")
    parser.add_argument("--fleet", default="default", help="fleet name on MQTT")
    parser.add_argument("--signing-key", default=None, metavar="FILE",
                        help="MAVLink 2 signing key for every link")
    parser.add_argument("--no-lockstep", action="store_true",
                        help="free-running simulator clock (default: lockstep)")
    parser.add_argument("--target-from", default=None, metavar="TLOG",
                        help="fly a real capture's position stream as the target")
    parser.add_argument("--target-sysid", type=int, default=None,
                        help="system id of the position stream in --target-from")
    parser.add_argument("--realtime", default="auto", metavar="PRIO|auto|off",
                        help="real-time (SCHED_FIFO) scheduling of the nine processes: a "
                        "priority 1..99, 'off', or 'auto' (default: priority "
                        f"{REALTIME_PRIORITY} where permitted, i.e. as root, with CAP_SYS_NICE "
                        "or a real-time limit, `ulimit -r`; otherwise off). It runs each "
                        "process's step to completion: on a small machine the fleet is then "
                        "faster and its latency tail much shorter")
    parser.add_argument("--web", nargs="?", type=int, const=8080, default=None, metavar="PORT",
                        help="serve the live view in a browser beside the fleet, on "
                        "http://127.0.0.1:PORT/ (default port 8080; see `fleettrack web`)")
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


def run(args: argparse.Namespace) -> int:
    from fleettrack.evaluation.runlog import RunLogError, load_run, score_run
    from fleettrack.launcher import Fleet, FleetSpec, free_base_port
    from fleettrack.ports import parse_udp
    from fleettrack.scenario import ScenarioError, load_scenario
    from tools import console

    try:
        scenario = load_scenario(args.scenario)
        gcs = None if args.gcs.lower() == "none" else parse_udp(args.gcs, "--gcs")
    except (ScenarioError, ValueError) as exc:
        console.error(str(exc))
        return 2
    if not args.speed > 0:
        console.error(f"--speed must be > 0, got {args.speed}")
        return 2
    try:
        realtime = realtime_priority(args.realtime)
    except ValueError as exc:
        console.error(str(exc))
        return 2
    if args.web is not None and not (0 <= args.web <= 65535 and args.mqtt != "none"):
        console.error("--web needs MQTT (not --mqtt none) and a port 0..65535, "
                      f"got port {args.web}")
        return 2
    out = Path(args.out or f"runs/{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    duration = args.duration if args.duration is not None else scenario.duration_s
    broker = None
    mqtt_url = args.mqtt
    if mqtt_url is None:
        try:
            from fleettrack.telemetry.broker import start_embedded_broker

            broker = start_embedded_broker()
            mqtt_url = broker.url
        except Exception as exc:  # noqa: BLE001 - MQTT is the ground's view, never required
            console.warn(f"no embedded MQTT broker ({exc}); running without MQTT")
            mqtt_url = None
    elif mqtt_url.lower() == "none":
        mqtt_url = None
    spec = FleetSpec(
        scenario=Path(args.scenario), n=scenario.n_uavs, out_dir=out, speed=args.speed,
        duration_s=args.duration, seed=args.seed, run=args.run,
        base_port=args.base_port or free_base_port(scenario.n_uavs), gcs=gcs,
        mqtt_url=mqtt_url, fleet_name=args.fleet,
        signing_key=Path(args.signing_key) if args.signing_key else None,
        lockstep=not args.no_lockstep, target_from=args.target_from,
        target_sysid=args.target_sysid, realtime=realtime,
    )
    fleet = Fleet(spec)
    console.note(f"fleet of {scenario.n_uavs} + simulator, {scenario.name}, x{args.speed:g}, "
                 f"{duration:g} s simulated; run directory {out}"
                 + (f"; MQTT {mqtt_url}" if mqtt_url else "")
                 + (f"; real-time SCHED_FIFO {realtime}" if realtime else "; normal scheduling"))
    started = time.monotonic()
    code = 1
    web = None
    try:
        if args.web is not None and mqtt_url:
            from .web import spawn

            out.mkdir(parents=True, exist_ok=True)
            web = spawn(mqtt_url, args.fleet, args.web, out / "web.log")
            console.note(f"live view: http://127.0.0.1:{args.web}/ (log {out}/web.log)")
        fleet.start()
        with console.progress("fleet", quiet=args.quiet) as bar:
            code = fleet.wait(lambda t: bar.update("flying", int(t * 10), int(duration * 10)))
    except KeyboardInterrupt:
        console.warn("interrupted: stopping the fleet")
    finally:
        codes = fleet.stop()
        if web is not None:
            web.terminate()
            web.wait(timeout=5)
        if broker is not None:
            broker.stop()
    wall = time.monotonic() - started
    (out / "processes.json").write_text(json.dumps({"exit_codes": codes, "wall_s": wall},
                                                   indent=2) + "\n")
    tlog = out / "run.tlog"
    if not tlog.exists():
        console.error(f"no tlog was written; see {out}/sim.log")
        return 1
    try:
        summary = score_run(load_run(tlog))
    except RunLogError as exc:
        console.error(str(exc))
        return 1
    summary["wall_s"] = wall
    (out / "score.json").write_text(json.dumps(summary, indent=2) + "\n")
    console.print_summary(summary)
    console.note(f"run directory: {out} (run.tlog, score.json, logs)")
    return 0 if code == 0 else 1
