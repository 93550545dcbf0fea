"""docker-test's compose runs and their checks (steps 5 and 6 of ci.py)."""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import tarfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

from ci_base import (
    ABORT,
    COMPOSE_FILE,
    FLAG_WITHIN_S,
    FLEET,
    IMAGE,
    MC_TOLERANCE,
    PROJECT,
    PROJECT_RESTART,
    RUNS_VOLUME,
    RUNS_VOLUME_RESTART,
    T0_WALL,
    Failure,
    Report,
    free_loopback_port,
    log,
    run,
    tail_of,
)
from ci_engine import (
    Tools,
)

# --- 5/6. the compose runs --------------------------------------------------------------

def compose_variables() -> set[str]:
    text = COMPOSE_FILE.read_text()
    return {m.group(1) for m in re.finditer(r"\$\{(\w+)", text)}


@dataclass
class Compose:
    """One compose project of the fleet: its own network, runs volume and broker port, so
    that the second run can come up while the first one is scored and taken down."""

    tools: Tools
    base_image: str
    broker_image: str
    work: Path
    project: str
    runs_volume: str
    mqtt_port: int = field(default_factory=free_loopback_port)
    overlays: tuple[Path, ...] = ()
    """Compose files laid over docker/compose.yaml (run 2: the direct-links one)."""

    def env(self, **settings: str) -> dict[str, str]:
        env = {k: v for k, v in self.tools.env.items() if k not in compose_variables()}
        mqtt_env = self.work / f"{self.project}-mqtt.env"
        if not mqtt_env.exists():  # the bring-up's fresh MQTT passwords, as a user's
            from tools.compose import write_mqtt_env

            write_mqtt_env(mqtt_env)
        env.update(IMAGE=IMAGE, PYTHON_IMAGE=self.base_image, MQTT_IMAGE=self.broker_image,
                   MQTT_ENV=str(mqtt_env),
                   RUNS_VOLUME=self.runs_volume, MQTT_HOST_PORT=str(self.mqtt_port), GCS="none",
                   FLEET=FLEET, WAIT_FOLLOWERS="90")
        env.update(settings)
        return env

    def cmd(self, *args: str) -> list[str]:
        files = [a for f in (COMPOSE_FILE, *self.overlays) for a in ("-f", str(f))]
        return list(self.tools.wrap([*self.tools.compose, "-p", self.project, *files, *args]))

    def run(self, *args: str, env: dict[str, str], timeout: float = 120,
            check: bool = True, out: IO[str] | None = None) -> subprocess.CompletedProcess[str]:
        return run(self.cmd(*args), timeout=timeout, env=env, check=check, out=out)

    def containers(self) -> dict[str, str]:
        """service -> container id, from the engine's labels (quicker than compose ps)."""
        done = self.tools.d("ps", "-a", "--filter",
                            f"label=com.docker.compose.project={self.project}",
                            "--format", '{{.Label "com.docker.compose.service"}} {{.ID}}')
        return dict(line.split() for line in done.stdout.splitlines() if line.strip())

    def read_run(self, container: str, run_name: str) -> Path:
        """The run directory, copied out of the runs volume: from the volume's own
        directory where the engine runs on this machine (no engine call but one
        inspect), else through the (stopped) simulator's container with docker cp."""
        dest = self.work / run_name
        shutil.rmtree(dest, ignore_errors=True)
        mount = self.tools.d("volume", "inspect", "-f", "{{.Mountpoint}}", self.runs_volume,
                             check=False, timeout=30).stdout.strip()
        src = Path(mount) / run_name if mount and not os.environ.get("DOCKER_HOST") else None
        if src is not None and src.is_dir() and not any(p.is_symlink() for p in src.rglob("*")):
            shutil.copytree(src, dest)
            return dest
        tarball = self.work / f"{run_name}.tar"
        with open(tarball, "wb") as out:
            done = subprocess.run([self.tools.docker, "cp", f"{container}:/runs/{run_name}", "-"],
                                  stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.PIPE,
                                  env=self.tools.env, timeout=120)
        if done.returncode != 0:
            raise Failure(f"cannot read {run_name} from volume {self.runs_volume}: "
                          f"{done.stderr.decode(errors='replace').strip()}")
        with tarfile.open(tarball) as tar:
            for member in tar.getmembers():
                if not (member.isfile() or member.isdir()) or member.name.startswith(("/", "..")) \
                        or ".." in Path(member.name).parts:
                    raise Failure(f"unexpected entry {member.name!r} in the runs volume")
            tar.extractall(self.work)  # noqa: S202 - checked above
        tarball.unlink()
        return dest

    def logs(self, name: str) -> None:
        """Every container's log (docker logs, in parallel: quicker than compose logs)."""
        ids = self.containers()
        with concurrent.futures.ThreadPoolExecutor(max_workers=len(ids) or 1) as pool:
            texts = pool.map(lambda cid: self.tools.d("logs", "-t", cid, check=False,
                                                      timeout=60).stdout, ids.values())
            with open(self.work / name, "w") as out:
                for service, text in zip(ids, texts, strict=True):
                    out.writelines(f"{service} | {line}\n" for line in text.splitlines())

    def down(self, env: dict[str, str]) -> None:
        with open(self.work / f"down-{self.project}.log", "a") as out:
            self.run("down", "-v", "--remove-orphans", "-t", "5", env=env, check=False,
                     timeout=180, out=out)

    def create(self, env: dict[str, str]) -> None:
        """`up --no-start`: the network, the volume and the containers, none started."""
        with open(self.work / f"create-{self.project}.log", "w") as out:
            self.run("up", "--no-start", "--no-build", env=env, out=out, timeout=180)
        log.info("  %s: containers created", self.project)

    def remove(self) -> None:
        """What `down -v` removes, in three engine calls (containers killed: their run
        has been read): quicker than compose's one-by-one teardown."""
        remove_project(self.tools, self.project, self.runs_volume)


class PaperRun:
    """Run 1: `compose up --exit-code-from sim` of a short paper.toml flight, attached.
    The simulator's lines are shown and timed; `flown` is set once its flight is over
    (the scoring and the teardown follow), so the next run may start then."""

    def __init__(self, compose: Compose, env: dict[str, str], report: Report, n: int,
                 timeout_s: float) -> None:
        self.compose, self.env, self.report, self.n = compose, env, report, n
        self.timeout_s = timeout_s
        self.joined = threading.Event()
        self.flown = threading.Event()
        self.timed_out = threading.Event()
        self.logpath = compose.work / "run1-compose.log"
        self.proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._timer: threading.Timer | None = None
        self._joined: set[str] = set()

    def start(self) -> None:
        self.proc = subprocess.Popen(self.compose.cmd("up", "--no-build", "--no-color",
                                                      "--exit-code-from", "sim"),
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, env=self.env, text=True)
        self._timer = threading.Timer(self.timeout_s, self._stop_it)
        self._timer.start()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _stop_it(self) -> None:
        self.timed_out.set()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # compose stops the containers

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        mark = self.report.mark
        with open(self.logpath, "w") as logf:
            for line in self.proc.stdout:
                logf.write(line)
                if line.startswith("Attaching to"):
                    mark("run 1: containers started")
                if not (re.match(r"^(sim[-_]1|sim)\s*\|", line) or "exited with code" in line):
                    continue
                log.info("  %s", line.rstrip()[:160])
                if m := re.search(r"UAV (\d+) joined", line):
                    self._joined.add(m.group(1))
                    if len(self._joined) == self.n:
                        mark(f"run 1: all {self.n} followers joined")
                        self.joined.set()
                elif " MQTT " in line and "connected" in line:
                    mark("run 1: simulator up")
                elif "run over" in line:
                    mark("run 1: flight over")
                    self.joined.set()
                    self.flown.set()
                elif "wrote /runs/" in line:
                    mark("run 1: scored")
        self.joined.set()
        self.flown.set()

    def finish(self) -> int:
        """The exit code of `compose up` (the simulator's), once every container stopped."""
        assert self.proc is not None and self._reader is not None and self._timer is not None
        try:
            code = self.proc.wait(timeout=self.timeout_s + 60)
            self._reader.join(timeout=30)
        finally:
            self._timer.cancel()
            self.kill()
        self.report.mark("run 1: fleet stopped")
        if self.timed_out.is_set():
            raise Failure(f"the compose run did not end in {self.timeout_s:.0f} s:"
                          f"{tail_of(self.logpath)}")
        return code

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


BROKER_OPTIONS = "/tmp/fleettrack-mqtt"  # noqa: S108 - inside the broker's container
"""Where docker/broker-start.sh leaves the viewer's mosquitto_sub/_pub option files."""


def check_broker_access(tools: Tools, broker: str, report: Report, prefix: str) -> None:
    """The compose broker's users and ACL, from inside its container: an anonymous client
    is refused at CONNECT, and the viewer's retained publish under the fleet's prefix is
    dropped (a subscriber finds nothing retained), while the fleet itself publishes (the
    run's clock is read as the viewer)."""
    probe = f"{prefix}/acl-probe"
    anon = tools.d("exec", broker, "mosquitto_sub", "-h", "127.0.0.1", "-p", "1883", "-t",
                   probe, "-E", "-W", "3", check=False, timeout=30)
    report.check("run 2 broker refuses an anonymous client", anon.returncode != 0,
                 f"mosquitto_sub without a user: exit {anon.returncode}, "
                 f"{(anon.stdout or '').strip()[:80]!r}")
    viewer = ["exec", "-e", f"XDG_CONFIG_HOME={BROKER_OPTIONS}", broker]
    pub = tools.d(*viewer, "mosquitto_pub", "-h", "127.0.0.1", "-p", "1883", "-t", probe,
                  "-r", "-m", "forged", check=False, timeout=30)
    got = tools.d(*viewer, "mosquitto_sub", "-h", "127.0.0.1", "-p", "1883", "-t", probe,
                  "-C", "1", "-W", "2", check=False, timeout=30)
    report.check("run 2 broker drops the viewer's publish (fleet user only)",
                 pub.returncode == 0 and "forged" not in (got.stdout or ""),
                 f"viewer published retained (exit {pub.returncode}); a subscriber then got "
                 f"{(got.stdout or '').strip()[:40]!r}")


class ClockWatch:
    """The run's clock and one companion's estimates, from the fleet's broker (read inside
    the broker's container with mosquitto_sub: nothing leaves the compose network). The
    clock is the latest simulation time in the simulator's truth or any companion's state,
    so one publisher falling behind does not stop it."""

    def __init__(self, tools: Tools, broker_container: str, uav: int, log_path: Path) -> None:
        self.t_s = -1.0  # the latest simulation time seen
        self.uav_t_s = -1.0  # the companion's latest state message
        self._truth = f"fleettrack/{FLEET}/sim/truth"
        self._state = f"fleettrack/{FLEET}/uav/{uav}/state"
        # as the broker's viewer, from its option file (docker/broker-start.sh)
        self._cmd = [tools.docker, "exec", "-e", f"XDG_CONFIG_HOME={BROKER_OPTIONS}",
                     broker_container, "mosquitto_sub", "-h", "127.0.0.1",
                     "-p", "1883", "-v", "-t", self._truth, "-t", f"fleettrack/{FLEET}/uav/+/state"]
        self._env = tools.env
        self._log_path = log_path  # every message seen, with its time of arrival
        self._closed = threading.Event()
        self._proc: subprocess.Popen[str] | None = None
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        # the broker may not listen yet when the first subscriber starts: start it again
        with open(self._log_path, "w") as out:
            while not self._closed.is_set():
                self._proc = subprocess.Popen(self._cmd, stdin=subprocess.DEVNULL,
                                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                              env=self._env, text=True)
                assert self._proc.stdout is not None
                for line in self._proc.stdout:
                    topic, _, payload = line.partition(" ")
                    with contextlib.suppress(ValueError, KeyError, TypeError):
                        t_s = float(json.loads(payload)["t_s"])
                        self.t_s = max(self.t_s, t_s)
                        if topic == self._state:
                            self.uav_t_s = t_s
                        out.write(f"{time.time() - T0_WALL:.3f} {topic} t={t_s:.2f}\n")
                self._proc.wait()
                self._closed.wait(0.2)

    def wait(self, what: str, cond: Any, timeout_s: float, sim_alive: Any) -> float:
        deadline = time.monotonic() + timeout_s
        next_alive = 0.0
        while not cond():
            now = time.monotonic()
            if now > deadline:
                raise Failure(f"timed out after {timeout_s:.0f} s waiting for {what} "
                              f"(simulator at t={self.t_s} s)")
            if ABORT.is_set():
                raise Failure(f"stopped while waiting for {what}")
            # the container's state through the CLI: a process each time, so twice a second
            if now >= next_alive:
                if not sim_alive():
                    raise Failure(f"the simulator exited while waiting for {what}")
                next_alive = now + 0.5
            time.sleep(0.02)
        return self.t_s

    def close(self) -> None:
        self._closed.set()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=5)
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        self._thread.join(timeout=5)


# --- the checks --------------------------------------------------------------------------

def monte_carlo(scenario_path: Path, duration_s: float, runs: int) -> tuple[dict, int]:
    """The offline evaluator's figures for the scenario cut to `duration_s`, and its
    number of followers."""
    from fleettrack.evaluation.montecarlo import evaluate
    from fleettrack.scenario import load_scenario

    sc = load_scenario(scenario_path)
    return evaluate(replace(sc, duration_s=duration_s), runs, sc.seed), sc.n_uavs


def check_paper_run(run_dir: Path, mc: dict, report: Report, n: int) -> None:
    score_path = run_dir / "score.json"
    if not report.check("run 1 scored in the volume", score_path.is_file(), str(score_path)):
        return
    score = json.loads(score_path.read_text())
    mc_rmse = {u["id"]: u["rmse_estimate_m"] for u in mc["uavs"]}
    ratios = {u["id"]: u["rmse_estimate_m"] / mc_rmse[u["id"]] for u in score["uavs"]}
    report.figures["run1_rmse_m"] = {u["id"]: round(u["rmse_estimate_m"], 3) for u in score["uavs"]}
    report.figures["run1_mc_rmse_m"] = {k: round(v, 3) for k, v in mc_rmse.items()}
    report.figures["run1_ratio_to_mc"] = {k: round(v, 3) for k, v in ratios.items()}
    worst = max(ratios.items(), key=lambda kv: abs(kv[1] - 1.0))
    report.check("run 1 every follower within 20 % of Monte Carlo",
                 len(ratios) == n and all(abs(r - 1.0) <= MC_TOLERANCE for r in ratios.values()),
                 f"worst UAV-{worst[0]} at {100 * (worst[1] - 1):+.1f} % "
                 f"({' '.join(f'{k}:{v:.2f}' for k, v in sorted(ratios.items()))})")
    faults = score["fdi"]["faults"]
    summary = [(f["type"], f["uav"], f["detected_fraction"], f["median_delay_s"]) for f in faults]
    report.figures["run1_faults"] = summary
    report.check("run 1 faults detected",
                 bool(faults) and all(f["detected_fraction"] == 1.0 for f in faults),
                 "; ".join(f"{t} {u}: detected {d:.0%}, median delay {m} s"
                           for t, u, d, m in summary))
    report.check("run 1 every follower joined",
                 score["missing"] == [] and len(score["joined"]) == n,
                 f"missing {score['missing']}")
    with contextlib.suppress(OSError, ValueError):
        sim = json.loads((run_dir / "sim-stats.json").read_text())
        report.figures["run1_sim"] = {k: sim.get(k) for k in (
            "speed_achieved", "wall_s", "barrier_timeouts", "pace_resets")}
        log.info("run 1 simulator: x%.1f achieved over %.1f s, %s barrier timeouts",
                 sim.get("speed_achieved") or 0.0, sim.get("wall_s") or 0.0,
                 sim.get("barrier_timeouts"))
    stats = [i for i in range(1, n + 1) if not (run_dir / f"uav{i}-stats.json").is_file()]
    report.check("run 1 companions stopped cleanly (stats written)", not stats,
                 "all stats written" if not stats else f"no stats from {stats}")


def check_restart_run(run_dir: Path, stopped: int, seen: dict[str, float], report: Report,
                      n: int) -> None:
    import numpy as np

    from fleettrack.core.topology import ring_neighbours
    from fleettrack.core.types import FaultKind, VerdictState
    from fleettrack.evaluation.runlog import load_run

    score_path = run_dir / "score.json"
    if not report.check("run 2 scored in the volume", score_path.is_file(), str(score_path)):
        return
    score = json.loads(score_path.read_text())
    run = load_run(run_dir / "run.tlog")
    t = run.t_s
    published = ~np.isnan(run.est_x[:, stopped - 1, 0])
    idx = np.flatnonzero(published)
    if not report.check(f"run 2 UAV-{stopped} published before and after", idx.size > 2,
                        f"{idx.size} estimates"):
        return
    gaps = np.diff(t[idx])
    k = int(np.argmax(gaps))
    t_gone, t_back = float(t[idx[k]]), float(t[idx[k + 1]])
    report.figures["run2_gap_s"] = [round(t_gone, 2), round(t_back, 2)]
    report.figures["run2_stop_seen_s"] = seen
    per_uav = {u["id"]: u["estimates_published"] for u in score["uavs"]}
    report.check(f"run 2 the score shows UAV-{stopped}'s gap",
                 t_back - t_gone >= 1.0 and per_uav[stopped] < min(
                     v for i, v in per_uav.items() if i != stopped),
                 f"no estimate from t={t_gone:.1f} to t={t_back:.1f} s; published "
                 f"{per_uav[stopped]} vs >= {min(v for i, v in per_uav.items() if i != stopped)} "
                 "by the others")
    neighbours = ring_neighbours(stopped, n)
    flagged: dict[int, float] = {}
    cleared: dict[int, float] = {}
    for tv, reporter, kind, state, subject, peer in run.verdicts:
        if reporter not in neighbours or kind is not FaultKind.CN or stopped not in (subject, peer):
            continue
        if state is VerdictState.DETECTED and tv >= t_gone - 1e-6 and tv < t_back:
            flagged.setdefault(reporter, tv - t_gone)
        if state is VerdictState.CLEARED and tv >= t_back - 1e-6:
            cleared.setdefault(reporter, tv - t_back)
    report.figures["run2_flagged_after_s"] = {k: round(v, 2) for k, v in flagged.items()}
    report.figures["run2_cleared_after_rejoin_s"] = {k: round(v, 2) for k, v in cleared.items()}
    report.check(f"run 2 both neighbours flag UAV-{stopped} within 1 s",
                 set(flagged) == set(neighbours)
                 and all(d <= FLAG_WITHIN_S for d in flagged.values()),
                 ", ".join(f"UAV-{r} after {flagged[r]:.2f} s" if r in flagged else
                           f"UAV-{r} never" for r in neighbours)
                 + f" (from its last estimate at t={t_gone:.1f} s)")
    report.check(f"run 2 UAV-{stopped} rejoins",
                 set(cleared) == set(neighbours) and score["missing"] == []
                 and score["joined"].get(str(stopped)) is not None,
                 f"estimates again from t={t_back:.1f} s; cleared by "
                 + ", ".join(f"UAV-{r} after {cleared[r]:.2f} s" if r in cleared else
                             f"UAV-{r} never" for r in neighbours))
    with contextlib.suppress(OSError, ValueError):
        sim = json.loads((run_dir / "sim-stats.json").read_text())
        report.figures["run2_sim_links"] = {k: sim.get(k) for k in ("links_kind", "forwarded")}
    links = report.figures.get("run2_sim_links", {})
    report.check("run 2 direct links: the simulator forwarded nothing",
                 links.get("links_kind") == "direct" and links.get("forwarded") == 0,
                 f"sim-stats.json: links_kind {links.get('links_kind')!r}, forwarded "
                 f"{links.get('forwarded')!r}")
    sel = t >= 3.0  # past the filters' start-up
    err = np.linalg.norm(run.est_x[sel, :, :2] - run.truth[sel, None, :2], axis=-1)
    others = {i + 1: float(np.sqrt(np.nanmean(err[:, i] ** 2))) for i in range(n)
              if i + 1 != stopped}
    worst = max(others.items(), key=lambda kv: kv[1])
    report.figures["run2_rmse_others_m"] = {k: round(v, 3) for k, v in others.items()}
    report.check("run 2 the others keep tracking", worst[1] < 1.0,
                 f"worst RMSE from t=3 s: UAV-{worst[0]} {worst[1]:.3f} m")


# --- the compose projects' leftovers --------------------------------------------------

PROJECTS = ((PROJECT, RUNS_VOLUME), (PROJECT_RESTART, RUNS_VOLUME_RESTART))


def project_items(tools: Tools, project: str, volume: str) -> list[tuple[str, str]]:
    """(kind, id) of every container and network of a compose project, and its volume."""
    label = f"label=com.docker.compose.project={project}"
    asks = (("container", ["ps", "-aq", "--filter", label]),
            ("network", ["network", "ls", "-q", "--filter", label]),
            ("volume", ["volume", "ls", "-q", "--filter", f"name=^{volume}$"]))
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(asks)) as pool:
        outs = pool.map(lambda a: tools.d(*a[1], check=False).stdout.split(), asks)
        return [(kind, x) for (kind, _), ids in zip(asks, outs, strict=True) for x in ids]


def remove_project(tools: Tools, project: str, volume: str) -> None:
    items = project_items(tools, project, volume)
    for kind, args in (("container", ["rm", "-f", "-v"]), ("network", ["network", "rm"]),
                       ("volume", ["volume", "rm", "-f"])):
        ids = [x for k, x in items if k == kind]
        if ids:
            tools.d(*args, *ids, check=False)


def leftovers(tools: Tools) -> list[str]:
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(PROJECTS)) as pool:
        found = pool.map(lambda pv: project_items(tools, *pv), PROJECTS)
        return [f"{kind} {x}" for items in found for kind, x in items]


def remove_leftovers(tools: Tools) -> None:
    for project, volume in PROJECTS:
        remove_project(tools, project, volume)
