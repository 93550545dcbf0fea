"""`python -m sim --scenario FILE ...`: the ground/target simulator process."""

from __future__ import annotations

import logging
import sys

from fleettrack.fleetfile import FleetFileError, load_fleet_file
from fleettrack.runtime import (
    BindError,
    apply_realtime,
    die_with_parent,
    exit_process,
    load_signing_key,
    run_async,
)
from fleettrack.scenario import ScenarioError, load_scenario
from fleettrack.scenario.checks import check_flight
from sim.config import config_from_args


def main(argv: list[str] | None = None) -> int:
    die_with_parent()
    cfg = config_from_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")
    try:  # the checks `up` makes (a live form, the --duration, the size)
        scenario = check_flight(load_scenario(cfg.scenario_path), cfg.duration_s)
        fleet = None if cfg.fleet_file is None else load_fleet_file(cfg.fleet_file,
                                                                    scenario.n_uavs)
        if fleet is not None and fleet.recorder is not None and (
                fleet.recorder[1] != cfg.ports.hub):
            raise FleetFileError(f"{cfg.fleet_file}: [recorder] port {fleet.recorder[1]} is not "
                                f"this simulator's hub port {cfg.ports.hub} (--base-port)")
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from fleettrack.launch_checks import direct_link_warning

    if cfg.links == "direct" and (text := direct_link_warning(scenario)):
        logging.getLogger("sim").warning("%s", text)
    from dataclasses import replace

    from fleettrack.scenario.world import generate
    from fleettrack.tlog.writer import TlogWriter
    from sim.ground import Ground

    truth = None
    target_from = cfg.target_from or scenario.target.from_tlog
    if target_from:
        # the capture read as montecarlo reads it: its fix gaps logged (sim.log; `up` shows
        # them from its own check) and carried in the run header, left out of the score
        from fleettrack.targets import capture_truth

        try:
            capture = capture_truth(target_from, scenario, cfg.target_sysid or
                                    scenario.target.tlog_sysid)
        except ValueError as exc:  # no usable position stream: the message names the file
            print(f"error: {exc}", file=sys.stderr)
            return 2
        logging.getLogger("sim").info("target path from %s", capture.describe(target_from))
        truth = capture.truth
        cfg = replace(cfg, truth_gaps_s=capture.gaps_s)
    seed = cfg.seed if cfg.seed is not None else scenario.seed
    world = generate(scenario, 1, seed, first_run=cfg.run, truth=truth)
    try:
        key = load_signing_key(cfg.signing_key_file)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    tlog_path = cfg.out_dir / "run.tlog"
    if tlog_path.exists():
        tlog_path.unlink()
    telemetry = None
    if cfg.mqtt_url:
        from fleettrack.telemetry.bridge import SimTelemetry
        from fleettrack.telemetry.mqtt import tls_options_of

        telemetry = SimTelemetry(cfg.mqtt_url, cfg.fleet_name, scenario,
                                 credentials=cfg.mqtt_credentials,
                                 tls=tls_options_of(cfg.mqtt_url, cfg.mqtt_ca))
    writer = TlogWriter(tlog_path, flush_interval_s=0.5)
    ground = Ground(cfg, scenario, world, writer, key, telemetry, fleet)
    if telemetry is not None:
        telemetry.attach(ground)
    apply_realtime(cfg.realtime)
    try:
        run_async(ground.run())
    except BindError as exc:  # the port was free when `up` checked it, taken since
        writer.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    logging.getLogger("sim").info("run over: %d steps, tlog %s", ground.step + 1, tlog_path)
    return 0


if __name__ == "__main__":
    exit_process(main())
