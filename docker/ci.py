#!/usr/bin/env python3
"""The fleet under a real Docker engine, end to end: `make docker-test`.

On a bare Debian machine with no standard input, as root:

1. installs what is missing (Debian's docker.io and docker-compose; mmdebstrap
   only when a base image must be made: on a machine that never ran the engine
   and reaches no registry, the base is made while the engine installs);
2. starts its own dockerd when none answers, and stops it at the end, also
   after a failure or a signal (a pid file left by a killed run is handled);
   on cgroup v1 the engine's cgroup weighs as much as the fleet's ten processes
   do natively for the run (--cpu-weight);
3. uses the upstream base and broker images (python:3.11-slim,
   eclipse-mosquitto:2) when they are here or can be pulled, and otherwise
   builds local stand-ins: the base with mmdebstrap from the Debian mirror apt
   uses, the broker from Debian's mosquitto on that base;
4. builds the project image (docker/Dockerfile; the machine's CA bundle, if
   PIP_CERT names one, goes to pip as a build secret, never into a layer), not
   at all when the image carries the digest of its current inputs, and checks
   its size and that its final stage has no build tools (beside run 1);
5. run 1: `docker compose -f docker/compose.yaml up --exit-code-from sim` of a
   short paper.toml flight; reads the score from the runs volume; every
   follower within 20 % of the Monte Carlo figure (computed from the start,
   beside the daemon and the images), both faults detected;
6. run 2, a compose project of its own that comes up as soon as run 1 is taken
   down, on direct links (docker/compose.direct.yaml over the hub file: fixed
   container addresses, the fleet file; the simulator must forward 0):
   nominal.toml; uav5's container is stopped mid-flight and started
   again: both its ring neighbours must flag it (CN) within 1 s of its last
   estimate, the score shows its gap, and it rejoins (estimates again, the
   neighbours clear it);
7. removes every container, network and volume it made (run 1 `down -v`,
   run 2 beside its checks), checks that none is left, and stops the daemon it
   started. Images stay as the build cache of the next run (--cold removes
   them first).

Progress goes to stderr with timings and a timeline of each run's phases, and
the CPU seconds used (containers, engine, compose and CLI, this script); the logs
of every step are kept in runs/docker-ci/ (summary.json has every figure). The
last line is `docker-test: N passed, M failed`.

    .venv/bin/python docker/ci.py [--cold] [--keep-daemon]

This file is the whole story (`flights`, `main`); its parts live beside it:
ci_base.py (constants, the report, running commands), ci_engine.py (steps 1-2),
ci_images.py (steps 3-4), ci_runs.py (steps 5-6 and the clean-up of step 7).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import json
import logging
import os
import resource
import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ci_base import (
    ABORT,
    DIRECT_FILE,
    FLEET,
    FLEET_PROCESSES,
    IMAGE,
    PROJECT,
    PROJECT_RESTART,
    ROOT,
    RUNS_VOLUME,
    RUNS_VOLUME_RESTART,
    UPSTREAM_BASE,
    UPSTREAM_BROKER,
    Elapsed,
    Failure,
    Report,
    log,
    os_release,
    step,
    tail_of,
)
from ci_engine import (
    CpuShare,
    Daemon,
    Tools,
    _comm,
    _pid_in,
    containers_cpu_s,
    process_cpu_s,
)
from ci_images import (
    EarlyBase,
    build_base,
    build_project,
    check_image_size,
    check_image_tools,
    check_image_versions,
    start_broker_build,
    upstream_or_local,
)
from ci_runs import (
    ClockWatch,
    Compose,
    PaperRun,
    check_broker_access,
    check_paper_run,
    check_restart_run,
    leftovers,
    monte_carlo,
    remove_leftovers,
)

# --- the whole story ------------------------------------------------------------------------

def followers_of(scenario: Path) -> int:
    from fleettrack.scenario import load_scenario

    return load_scenario(scenario).n_uavs


def _in_background(report: Report, what: str, fn: Any, *args: Any) -> None:
    """A part run in a thread of its own: its failure becomes a failed check."""
    try:
        fn(*args)
    except Failure as exc:
        report.check(f"{what} ran to the end", False, str(exc))
    except Exception as exc:  # a bug: reported, the other parts go on
        logging.exception("unexpected error in %s", what)
        report.check(f"{what} ran to the end", False, f"{type(exc).__name__}: {exc}")


def flights(tools: Tools, args: argparse.Namespace, work: Path, report: Report,
            mc_future: concurrent.futures.Future[tuple[dict, int]],
            pool: concurrent.futures.ThreadPoolExecutor, early: EarlyBase | None) -> None:
    if args.cold:
        with step(report, "cold start: removing this script's images and the build cache"):
            for ref in (IMAGE, args.local_base, args.local_broker):
                tools.d("rmi", "-f", ref, check=False)
            tools.d("builder", "prune", "-af", timeout=300, check=False)

    with step(report, "base and broker images"):
        # both looked up (and, where a registry answers, pulled) at once
        base_f = pool.submit(upstream_or_local, tools, args.base, args.local_base, work)
        broker_f = pool.submit(upstream_or_local, tools, UPSTREAM_BROKER, args.local_broker, work)
        base = base_f.result()
        if base is None:
            build_base(tools, args.local_base, work, early)
            base = args.local_base
        elif early is not None:
            early.discard()
        broker = broker_f.result()
        broker_build = None
        if broker is None:
            broker_build = start_broker_build(tools, args.local_broker, base, work)
            broker = args.local_broker
    report.figures["base_image"], report.figures["broker_image"] = base, broker

    with step(report, f"project image {IMAGE} (base {base})"):
        try:
            build_project(tools, base, work, report)
        finally:
            if broker_build is not None:
                if broker_build.wait(timeout=600) != 0:
                    raise Failure("building the broker image failed:"
                                  + tail_of(work / "broker-build.log"))
                log.info("built %s", broker)
        check_image_size(tools, report)

    remove_leftovers(tools)  # of a run killed before it could clean up
    background = [pool.submit(_in_background, report, "the image check", check_image_tools,
                              tools, report),
                  pool.submit(_in_background, report, "the image's versions",
                              check_image_versions, tools, report)]
    paper = Compose(tools, base, broker, work, PROJECT, RUNS_VOLUME)
    restart = Compose(tools, base, broker, work, PROJECT_RESTART, RUNS_VOLUME_RESTART,
                      overlays=(DIRECT_FILE,))

    created: list[concurrent.futures.Future[Any]] = []

    def create_run2() -> None:
        # run 2's network, volume and containers made (not started) beside run 1's flight:
        # engine work only, no process starts up; `up -d` then only starts them
        if 2 in args.runs and not created:
            created.append(pool.submit(restart.create, restart_env(restart, args)))

    def start_run2() -> None:
        background.append(pool.submit(_in_background, report, "run 2", flight_restart, tools,
                                      restart, args, work, report, created))

    try:
        if 1 in args.runs:
            # run 2 comes up once run 1 is taken down (--run2-at: or sooner, beside it)
            flight_paper(paper, args, report, mc_future,
                         start_run2 if 2 in args.runs else lambda: None, create_run2)
        elif 2 in args.runs:
            start_run2()
    except BaseException:
        ABORT.set()
        raise
    finally:
        for f in background:
            f.result()


def flight_paper(compose: Compose, args: argparse.Namespace, report: Report,
                 mc_future: concurrent.futures.Future[tuple[dict, int]],
                 start_next: Any, prepare_next: Any) -> None:
    n = followers_of(ROOT / "scenarios" / "paper.toml")
    env = compose.env(SCENARIO="scenarios/paper.toml", SPEED=str(args.speed),
                      DURATION=str(args.duration), RUN="ci-paper")
    up = PaperRun(compose, env, report, n, timeout_s=600)
    started_next = False
    try:
        with step(report, f"run 1: compose up, paper.toml, {args.duration:g} s at x{args.speed:g}"):
            up.start()
            # run 2 comes up once run 1 is taken down (by default: see --run2-at), or once
            # its flight is over (beside its scoring and teardown), or once its start-up
            # is over (beside its flight)
            while not up.joined.wait(0.5):
                if ABORT.is_set():
                    raise Failure("run 1 stopped")
            prepare_next()
            if args.run2_at != "down":
                while not (up.joined if args.run2_at == "joined" else up.flown).wait(0.5):
                    if ABORT.is_set():
                        raise Failure("run 1 stopped")
                start_next()
                started_next = True
            code = up.finish()
            report.check("run 1 exit code from the simulator", code == 0,
                         f"docker compose up --exit-code-from sim: {code}")
            sim = compose.containers().get("sim")
            if sim is None:
                raise Failure("run 1 left no simulator container to read the run from")
            run_dir = compose.read_run(sim, "ci-paper")
            report.mark("run 1: run read from the volume")
        with step(report, "run 1: checking the score against Monte Carlo"):
            mc, _ = mc_future.result(timeout=600)
            check_paper_run(run_dir, mc, report, n)
    finally:
        up.kill()
        compose.down(env)
        report.mark("run 1: taken down")
        if not started_next:
            start_next()  # also when run 1 failed


def restart_env(compose: Compose, args: argparse.Namespace) -> dict[str, str]:
    return compose.env(SCENARIO="scenarios/nominal.toml", SPEED=str(args.restart_speed),
                       DURATION=str(args.restart_duration), RUN="ci-restart")


def flight_restart(tools: Tools, compose: Compose, args: argparse.Namespace, work: Path,
                   report: Report, created: list[concurrent.futures.Future[Any]]) -> None:
    n = followers_of(ROOT / "scenarios" / "nominal.toml")
    env2 = restart_env(compose, args)
    for f in created:
        f.result()  # made beside run 1's flight: `up -d` starts them
    stopped = args.stop_uav
    seen: dict[str, float] = {}
    watch = None
    mark = report.mark
    try:
        with step(report, f"run 2: uav{stopped} stopped mid-flight and started again"):
            with open(work / "run2-compose.log", "w") as out:
                compose.run("up", "-d", "--no-build", env=env2, out=out, timeout=180)
            mark("run 2: fleet up (detached)")
            ids = compose.containers()
            missing = {"sim", "mosquitto", f"uav{stopped}"} - set(ids)
            if missing:
                raise Failure(f"compose up -d started no container for {sorted(missing)}")
            sim, uav = ids["sim"], ids[f"uav{stopped}"]
            watch = ClockWatch(tools, ids["mosquitto"], stopped, work / "run2-clock.log")

            def sim_alive() -> bool:
                state = tools.d("inspect", "-f", "{{.State.Running}}", sim, check=False)
                return state.stdout.strip() == "true"

            w = watch
            w.wait("the clock to start", lambda: w.t_s > 0, 600, sim_alive)
            mark("run 2: clock running")
            access = threading.Thread(target=_in_background, args=(
                report, "the broker's access check", check_broker_access, tools,
                ids["mosquitto"], report, f"fleettrack/{FLEET}"))
            access.start()
            seen["stop_at_s"] = w.wait(f"t={args.stop_at} s", lambda: w.t_s >= args.stop_at,
                                       600, sim_alive)
            tools.d("stop", "-t", "5", uav)  # SIGTERM, as `docker compose stop uav5`
            seen["stopped_by_s"] = w.t_s
            mark(f"run 2: uav{stopped} stopped at sim t={seen['stop_at_s']:.1f}.."
                 f"{seen['stopped_by_s']:.1f} s")
            seen["start_at_s"] = w.wait(f"t={seen['stopped_by_s'] + args.gap:.1f} s",
                                        lambda: w.t_s >= seen["stopped_by_s"] + args.gap,
                                        60, sim_alive)
            tools.d("start", uav)
            mark(f"run 2: uav{stopped} started again at sim t={seen['start_at_s']:.1f} s")
            seen["rejoined_s"] = w.wait(f"uav{stopped} to publish again",
                                        lambda: w.uav_t_s > seen["start_at_s"], 600, sim_alive)
            mark(f"run 2: uav{stopped} estimates again at sim t={w.uav_t_s:.1f} s")
            seen["rejoined_s"] = max(seen["rejoined_s"], w.uav_t_s)
            seen["end_at_s"] = w.wait("the fleet to run on", lambda: w.t_s >= seen[
                "rejoined_s"] + args.after, 300, sim_alive)
            # the run ends as a user ends it: SIGTERM to the simulator, which closes the
            # tlog; its container's entry point scores it and exits with the status
            # (a signal, not `docker stop`: its kill deadline would also cover the scoring)
            tools.d("kill", "--signal", "TERM", sim)
            mark(f"run 2: simulator sent SIGTERM at sim t={seen['end_at_s']:.1f} s")
            try:
                code = int(tools.d("wait", sim, timeout=300).stdout.strip() or -1)
            except Failure as exc:
                raise Failure("the simulator's container did not exit within 300 s of "
                              "SIGTERM") from exc
            mark("run 2: simulator scored the run and exited")
            report.check("run 2 exit code from the simulator", code == 0,
                         f"sim stopped at t={seen['end_at_s']:.1f} s, exited {code}")
            run_dir = compose.read_run(sim, "ci-restart")
            mark("run 2: run read from the volume")
            access.join()
        # the logs and the teardown beside the checks
        teardown = threading.Thread(target=_logs_and_down, args=(compose, env2, watch, report))
        teardown.start()
        watch = None
        try:
            with step(report, "run 2: checking the gap and the rejoin"):
                check_restart_run(run_dir, stopped, seen, report, n)
        finally:
            teardown.join()
    finally:
        if watch is not None:
            _logs_and_down(compose, env2, watch, report)


def _logs_and_down(compose: Compose, env: dict[str, str], watch: ClockWatch | None,
                   report: Report) -> None:
    if watch is not None:
        watch.close()
    compose.logs("run2-fleet.log")
    compose.remove()
    report.mark("run 2: taken down")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]))
    ap.add_argument("--cold", action="store_true",
                    help="remove this script's images and the build cache first (a cold run)")
    ap.add_argument("--runs", type=lambda s: {int(x) for x in s.split(",")}, default={1, 2},
                    metavar="1,2", help="which of the two runs to fly (default both)")
    ap.add_argument("--keep-daemon", action="store_true",
                    help="leave a dockerd this script started running")
    ap.add_argument("--base", default=os.environ.get("PYTHON_IMAGE", UPSTREAM_BASE),
                    help=f"base image to try first (default {UPSTREAM_BASE})")
    ap.add_argument("--duration", type=float, default=40.0,
                    help="run 1: simulated seconds of paper.toml (default 40)")
    ap.add_argument("--speed", type=float, default=10.0, help="run 1: speed factor (default 10)")
    ap.add_argument("--mc-runs", type=int, default=200, help="Monte Carlo runs (default 200)")
    ap.add_argument("--restart-duration", type=float, default=120.0,
                    help="run 2: longest run of nominal.toml, simulated seconds (default 120;"
                    " the run is stopped once the companion is back)")
    ap.add_argument("--restart-speed", type=float, default=5.0,
                    help="run 2: speed factor (default 5)")
    ap.add_argument("--run2-at", choices=("down", "flown", "joined"), default="down",
                    help="when run 2 comes up: once run 1 is taken down (default: once, "
                    "run 2's containers starting while run 1's were stopped stalled the "
                    "engine for 9 minutes), once run 1's flight is over (beside its "
                    "teardown), or once run 1's followers have all joined (beside its "
                    "flight)")
    ap.add_argument("--stop-uav", type=int, default=5, help="run 2: the companion stopped")
    ap.add_argument("--stop-at", type=float, default=5.0,
                    help="run 2: simulated time to stop it at (default 5)")
    ap.add_argument("--gap", type=float, default=2.0,
                    help="run 2: simulated seconds it stays stopped (default 2)")
    ap.add_argument("--after", type=float, default=1.5,
                    help="run 2: simulated seconds the run goes on once it is back (default "
                    "1.5; its neighbours clear it 0.1 s after its first estimate)")
    ap.add_argument("--cpu-weight", type=int, default=FLEET_PROCESSES, metavar="N",
                    help="CPU weight of the engine's cgroup during the run, in processes "
                    f"(cgroup v1; default {FLEET_PROCESSES}, as the fleet's processes weigh "
                    "natively; 0: leave it as it is)")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "docker-ci",
                    help="logs and the runs read back (default runs/docker-ci)")
    args = ap.parse_args(argv)
    codename = os_release().get("VERSION_CODENAME") or "bookworm"
    args.local_base = f"fleettrack-ci/python:{codename}"
    args.local_broker = f"fleettrack-ci/mosquitto:{codename}"
    if not 1 <= args.stop_uav <= 8:
        ap.error("--stop-uav must be 1..8 (the compose file's companions)")
    if args.stop_at + args.gap + args.after + 10 >= args.restart_duration:
        ap.error("--restart-duration must leave 10 s past --stop-at + --gap + --after")

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(Elapsed())
    logging.basicConfig(level=logging.INFO, handlers=[handler])

    def on_signal(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, on_signal)

    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    state = Path("/run/fleettrack-docker-ci") if os.geteuid() == 0 else args.work / "daemon"
    report = Report()
    t0 = time.monotonic()
    daemon: Daemon | None = None
    tools: Tools | None = None
    share = CpuShare(args.cpu_weight)
    cpu0 = containers_cpu_s()
    cpu: dict[str, float | None] = {}
    engine_s, engine_known = 0.0, False
    ours = False
    error = None
    # the oracle of run 1 (CPU, no engine) from the start, beside the daemon and the images
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=8, thread_name_prefix="ci")
    mc_future = pool.submit(monte_carlo, ROOT / "scenarios" / "paper.toml", args.duration,
                            args.mc_runs)
    early = None
    try:
        if EarlyBase.wanted():
            with step(report, "local base started (mmdebstrap)"):
                early = EarlyBase(args.work)
                early.start()
        with step(report, "tools (docker.io, docker-compose)"):
            tools = Tools.find(args.work)
        with step(report, "Docker daemon"):
            log.info("CPU weight of the engine's cgroup: %s", share.raise_())
            daemon = Daemon(tools, state, share)
            ours = daemon.ensure()
            driver = tools.d("info", "-f", "{{.CgroupDriver}}", check=False).stdout.strip()
            if share.active and driver != "cgroupfs":
                share.restore()  # the containers are not under /docker
                log.info("cgroup driver %s: the weight is put back", driver or "?")
            tools.wrap = share.wrap
        flights(tools, args, args.work, report, mc_future, pool, early)
    except Failure as exc:
        error = str(exc)
    except BaseException as exc:  # a signal or a bug: clean up, then report it
        error = f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, (SystemExit, KeyboardInterrupt)):
            logging.exception("unexpected error")
    finally:
        with contextlib.suppress(BaseException):
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        t_clean = time.monotonic()
        if error:
            ABORT.set()
        pool.shutdown(wait=True, cancel_futures=True)  # the parts in threads end (bounded)
        if early is not None:
            early.discard()
        if tools is not None and daemon is not None and daemon.answers(10):
            try:  # an engine that answers a ping may still hang on a listing
                left = leftovers(tools)
                if left:
                    remove_leftovers(tools)
                found = "none" if not left else " ".join(left)
            except Failure as exc:  # the daemon is still stopped below
                left, found = ["?"], f"could not be listed: {exc}"
            report.check("nothing left behind (containers, networks, volumes)", not left,
                         found)
        c1 = containers_cpu_s()
        cpu["containers"] = None if cpu0 is None or c1 is None else c1 - cpu0
        if daemon is not None and daemon.pid:  # a daemon this run started or adopted
            engine_s = process_cpu_s(daemon.pid) + process_cpu_s(_pid_in(Daemon.CONTAINERD_PID))
            engine_known = True
        if daemon is not None and ours and not args.keep_daemon:
            pids = [daemon.pid, _pid_in(Daemon.CONTAINERD_PID)]
            daemon.stop()
            alive = [p for p in pids if p and _comm(p) in ("dockerd", "containerd")]
            report.check("the daemon this run started is stopped", not alive,
                         "dockerd gone" if not alive else f"still running: {alive}")
        share.restore()  # once the engine has left the cgroup
        report.timings_s["cleanup"] = round(time.monotonic() - t_clean, 1)
        report.mark("done")
    report.timings_s["total"] = round(time.monotonic() - t0, 1)
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    cpu["this script"] = me.ru_utime + me.ru_stime
    # the waited-for children: compose and the docker CLI, and dockerd once it is stopped
    # (a daemon that was not ours, or is kept, is not among them)
    stopped_ours = ours and not args.keep_daemon
    cpu["compose and docker CLI"] = kids.ru_utime + kids.ru_stime - (
        engine_s if stopped_ours else 0.0)
    cpu["engine (dockerd, containerd)"] = engine_s if engine_known else None
    report.figures["cpu_s"] = {k: None if v is None else round(v, 1) for k, v in cpu.items()}
    known = sum(v for v in cpu.values() if v is not None)
    log.info("CPU: %s; %.1f s in all over %.1f s (%.2f of %d cores)",
             ", ".join(f"{k} {v:.1f} s" for k, v in cpu.items() if v is not None), known,
             report.timings_s["total"], known / max(report.timings_s["total"], 1e-9),
             os.cpu_count() or 1)
    if error:
        report.check("docker test ran to the end", False, error)
    summary = {"checks": [{"name": c, "ok": ok, "detail": d} for c, ok, d in report.checks],
               "timings_s": report.timings_s, "timeline_s": report.timeline_s,
               "figures": report.figures}
    (args.work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    log.info("timings: %s", ", ".join(f"{k} {v:.1f} s" for k, v in report.timings_s.items()))
    log.info("timeline: %s", ", ".join(f"{v:.1f} {k}" for k, v in sorted(
        report.timeline_s.items(), key=lambda kv: kv[1])))
    log.info("summary: %s", args.work / "summary.json")
    passed = len(report.checks) - report.failed
    print(f"docker-test: {passed} passed, {report.failed} failed", flush=True)
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main())
