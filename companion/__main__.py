"""`python -m companion --id N --scenario FILE ...`: one follower process."""

from __future__ import annotations

import signal
import types

EARLY_SIGNALS: list[int] = []
"""SIGTERM/SIGINT that came while the process was still starting (its imports): the
companion stops as soon as it runs, and leaves its vehicle safe first."""


def _early_stop(signum: int, frame: types.FrameType | None) -> None:
    EARLY_SIGNALS.append(signum)


if __name__ == "__main__":  # the process itself, not an import of this module
    for _sig in (signal.SIGTERM, signal.SIGINT):  # before the slow imports below
        signal.signal(_sig, _early_stop)
    # the launcher starts companions with both blocked (a stop that came while Python
    # started is pending): now they are caught
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGTERM, signal.SIGINT))

import logging  # noqa: E402 - after the early signal handlers, on purpose
import sys  # noqa: E402

from companion.config import config_from_args  # noqa: E402
from fleettrack.fleetfile import load_fleet_file  # noqa: E402
from fleettrack.runtime import (  # noqa: E402
    BindError,
    apply_realtime,
    die_with_parent,
    exit_process,
    load_signing_key,
    run_async,
    startup_priority,
)
from fleettrack.scenario import ScenarioError, load_scenario, scenario_digest  # noqa: E402
from fleettrack.scenario.checks import check_flight  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    die_with_parent()
    cfg = config_from_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format=f"%(asctime)s uav{cfg.uav} %(levelname)s %(message)s")
    # The start-up (the scenario, the node, the filter's imports of filterpy and scipy:
    # nearly all of a restart's time) runs real-time too, one priority below the fleet's
    # steps, so a companion restarted on a loaded machine is back in about the time it
    # takes alone, without delaying the running fleet's steps.
    refused = apply_realtime(startup_priority(cfg.realtime))
    try:
        scenario = load_scenario(cfg.scenario_path)
        scenario = check_flight(scenario)
        digest = scenario_digest(cfg.scenario_path)
        key = load_signing_key(cfg.signing_key_file)
        fleet = (None if cfg.fleet_file is None
                 else load_fleet_file(cfg.fleet_file, scenario.n_uavs))
        if fleet is not None:
            fleet.address(cfg.uav)  # our own entry: what we bind
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from companion.node import CompanionNode

    telemetry = None
    if cfg.mqtt_url:
        from fleettrack.telemetry.bridge import CompanionTelemetry
        from fleettrack.telemetry.mqtt import tls_options_of

        telemetry = CompanionTelemetry(cfg.mqtt_url, cfg.fleet_name, cfg.uav, cfg.mqtt_rate_hz,
                                       credentials=cfg.mqtt_credentials,
                                       tls=tls_options_of(cfg.mqtt_url, cfg.mqtt_ca))
    try:
        node = CompanionNode(cfg, scenario, key, telemetry, scenario_digest=digest,
                             fleet=fleet, early_signals=EARLY_SIGNALS)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if refused is None:  # else it said why once
        apply_realtime(cfg.realtime)
    try:
        run_async(node.run())
    except BindError as exc:  # its port was free when `up` checked it, taken since
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if node.refused is not None:
        print(f"error: {node.refused}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    exit_process(main())
