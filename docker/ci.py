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
6. run 2, a compose project of its own that comes up as soon as run 1's flight
   is over: nominal.toml; uav5's container is stopped mid-flight and started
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
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import hashlib
import json
import logging
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COMPOSE_FILE = ROOT / "docker" / "compose.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"
BROKER_DOCKERFILE = ROOT / "docker" / "broker.Dockerfile"

PROJECT = "fleettrack-ci"  # run 1
PROJECT_RESTART = "fleettrack-ci-restart"  # run 2
IMAGE = "fleettrack:ci"
RUNS_VOLUME = "fleettrack-ci-runs"
RUNS_VOLUME_RESTART = "fleettrack-ci-restart-runs"
FLEET = "ci"
UPSTREAM_BASE = "python:3.11-slim"
UPSTREAM_BROKER = "eclipse-mosquitto:2"
BASE_PACKAGES = "passwd,python3,python3-venv,ca-certificates"

FLEET_PROCESSES = 10  # the simulator, 8 companions, the broker
MAX_IMAGE_MB = 700.0
MC_TOLERANCE = 0.20
FLAG_WITHIN_S = 1.0
BUILD_TOOLS = ("gcc", "cc", "c++", "g++", "make", "ld", "as", "cpp")

log = logging.getLogger("docker-ci")


class Failure(Exception):
    """A step could not be done; the message says what to fix."""


# set when the run is being stopped (a failure elsewhere, a signal): waits end early
ABORT = threading.Event()


# --- small helpers ---------------------------------------------------------------

class _Elapsed(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"[{record.created - _T0_WALL:6.1f} s] {record.getMessage()}"


_T0_WALL = time.time()


def run(cmd: Sequence[str], *, timeout: float, env: dict[str, str] | None = None,
        check: bool = True, out: IO[str] | None = None, input_file: IO[bytes] | None = None,
        quiet: bool = False) -> subprocess.CompletedProcess[str]:
    """Run a command with no terminal input; its output goes to `out` or is captured."""
    if not quiet:
        log.debug("$ %s", " ".join(cmd))
    try:
        done = subprocess.run(list(cmd), stdin=input_file or subprocess.DEVNULL, env=env,
                              stdout=out if out is not None else subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        raise Failure(f"`{' '.join(cmd[:4])} ...` did not finish in {timeout:.0f} s") from exc
    except FileNotFoundError as exc:
        raise Failure(f"{cmd[0]} is not installed") from exc
    if check and done.returncode != 0:
        tail = (done.stdout or "").strip().splitlines()[-15:]
        raise Failure(f"`{' '.join(cmd[:5])} ...` exited with {done.returncode}"
                      + ("\n  " + "\n  ".join(tail) if tail else ""))
    return done


def tail_of(path: Path, lines: int = 25) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return ""
    return "\n  ".join(["", *text])


def free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def os_release() -> dict[str, str]:
    out = {}
    with contextlib.suppress(OSError):
        for line in Path("/etc/os-release").read_text().splitlines():
            key, _, value = line.partition("=")
            out[key] = value.strip().strip('"')
    return out


def debian_mirror() -> str:
    """The first Debian archive apt is configured with (deb822 or one-line sources)."""
    sources = [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*"))]
    for path in sources:
        try:
            text = path.read_text()
        except OSError:
            continue
        if path.suffix == ".sources":
            for block in text.split("\n\n"):
                fields = dict(re.findall(r"^(\w[\w-]*):\s*(.+)$", block, re.M))
                if "deb" in fields.get("Types", "").split() and fields.get("Enabled") != "no":
                    for uri in fields.get("URIs", "").split():
                        if "security" not in uri:
                            return uri
        else:
            for m in re.finditer(r"^deb\s+(?:\[[^]]*\]\s+)?(\S+)", text, re.M):
                if "security" not in m.group(1):
                    return m.group(1)
    return "http://deb.debian.org/debian"


@dataclass
class Report:
    """What passed and failed, the timings, the timeline and the figures."""

    checks: list[tuple[str, bool, str]] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    timeline_s: dict[str, float] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)

    def check(self, name: str, ok: bool, detail: str) -> bool:
        self.checks.append((name, ok, detail))
        (log.info if ok else log.error)("%s %s: %s", "PASS" if ok else "FAIL", name, detail)
        return ok

    def mark(self, name: str) -> None:
        """A point of the timeline (seconds since the start), shown as it happens."""
        self.timeline_s[name] = round(time.time() - _T0_WALL, 2)
        log.info("  - %s", name)

    @property
    def failed(self) -> int:
        return sum(not ok for _, ok, _ in self.checks)


@contextlib.contextmanager
def step(report: Report, name: str) -> Iterator[None]:
    log.info("%s ...", name)
    t0 = time.monotonic()
    try:
        yield
    finally:
        report.timings_s[name] = round(time.monotonic() - t0, 1)
        log.info("%s: %.1f s", name, report.timings_s[name])


# --- 1. tools ---------------------------------------------------------------------

def apt_install(packages: list[str], out: IO[str]) -> None:
    if os.geteuid() != 0:
        raise Failure(f"missing {' '.join(packages)}: install them (apt-get install "
                      f"{' '.join(packages)}) or run as root")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    # no fsync per unpacked file (a machine set up for CI; a crash means a new one)
    cmd = ["apt-get", "install", "-y", "-qq", "--no-install-recommends",
           "-o", "Dpkg::Options::=--force-unsafe-io", *packages]
    if run(cmd, timeout=600, env=env, check=False, out=out).returncode != 0:
        # no package lists yet, or old ones: fetch them once and try again
        run(["apt-get", "update", "-qq"], timeout=300, env=env, out=out)
        run(cmd, timeout=600, env=env, out=out)


@dataclass
class Tools:
    docker: str
    dockerd: str | None
    compose: list[str]
    env: dict[str, str]
    # how compose is started: in the engine's cgroup where its weight was raised (it
    # brings the fleet up and down, as the launcher does natively)
    wrap: Any = field(default=lambda cmd: cmd)

    @staticmethod
    def find(work: Path) -> Tools:
        # Debian's CLI first: a newer `docker` earlier on PATH may lack buildx, which
        # DOCKER_BUILDKIT=1 then needs
        docker = "/usr/bin/docker" if os.access("/usr/bin/docker", os.X_OK) else shutil.which(
            "docker")
        dockerd = shutil.which("dockerd") or (
            "/usr/sbin/dockerd" if os.access("/usr/sbin/dockerd", os.X_OK) else None)
        need = []
        if docker is None or dockerd is None:
            need.append("docker.io")
        compose = None if need else Tools._compose(docker)
        if compose is None:
            need.append("docker-compose")
        if need and shutil.which("mmdebstrap") is None and not Path(
                "/var/lib/docker/image").is_dir():
            # a machine that never ran the engine has no base image either: where no
            # registry answers, the base is made with mmdebstrap, so it comes in the
            # same install (one apt run, not two)
            need.append("mmdebstrap")
        if need:
            with open(work / "apt.log", "a") as out:
                log.info("installing %s", " ".join(need))
                apt_install(need, out)
            docker = "/usr/bin/docker"
            dockerd = shutil.which("dockerd") or "/usr/sbin/dockerd"
            compose = Tools._compose(docker)
        if compose is None or docker is None:
            raise Failure("no docker compose after installing docker.io and docker-compose")
        env = dict(os.environ)
        env.update(DOCKER_BUILDKIT="1", COMPOSE_DOCKER_CLI_BUILD="1",
                   PATH=f"{Path(docker).parent}{os.pathsep}{os.environ.get('PATH', '')}")
        return Tools(docker, dockerd, compose, env)

    # where the CLI looks for its plugins (docker compose v2 is one)
    PLUGIN_DIRS = (Path.home() / ".docker" / "cli-plugins",
                   *(Path(p) / "docker" / "cli-plugins" for p in (
                       "/usr/local/lib", "/usr/local/libexec", "/usr/lib", "/usr/libexec")))

    @staticmethod
    def _compose(docker: str | None) -> list[str] | None:
        # `docker compose` (v2) where the plugin is installed, else docker-compose (v1)
        plugin = any((d / "docker-compose").is_file() for d in Tools.PLUGIN_DIRS)
        if docker and plugin and subprocess.run([docker, "compose", "version"],
                                                capture_output=True, stdin=subprocess.DEVNULL,
                                                timeout=30).returncode == 0:
            return [docker, "compose"]
        exe = shutil.which("docker-compose")
        return [exe] if exe else None

    def d(self, *args: str, timeout: float = 120, check: bool = True,
          out: IO[str] | None = None) -> subprocess.CompletedProcess[str]:
        return run([self.docker, *args], timeout=timeout, env=self.env, check=check, out=out)


# --- 2. the daemon ------------------------------------------------------------------

def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def _pid_in(path: Path) -> int:
    try:
        return int(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


def _pings(path: str) -> bool:
    """The Docker API at the unix socket `path` answers GET /_ping with 200 OK."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(2.0)
            s.connect(path)
            s.sendall(b"GET /_ping HTTP/1.0\r\nHost: docker\r\n\r\n")
            return s.recv(64).split(b"\r\n", 1)[0].split()[1:2] == [b"200"]
    except (OSError, IndexError):
        return False


class CpuShare:
    """The CPU weight of the engine's cgroup while the test runs (cgroup v1).

    With the cgroupfs driver every container's cpu group sits under one parent,
    /docker, and that parent weighs as much as one process outside it: on a busy
    machine the whole fleet gets the share of one native process (at load 14 its
    companions took 20-30 s to start, 4 s natively). For the run the parent weighs
    as much as the fleet's processes do natively (`processes` x 1024), and a dockerd
    started here runs in it too (with containerd, the shims and runc: they start
    and stop the containers, on the path of every step), and so does compose (it
    brings the fleet up and down, as the launcher does natively). The weight it had
    is put back at the end. Nothing is changed where there is no cgroup v1 cpu hierarchy
    or it is not writable, or with processes=0."""

    ROOT = Path("/sys/fs/cgroup/cpu")
    PARENT = ROOT / "docker"

    def __init__(self, processes: int) -> None:
        self.processes = processes
        self.old: str | None = None
        self.made = False

    @property
    def active(self) -> bool:
        return self.old is not None

    def raise_(self) -> str:
        if self.processes <= 0:
            return "left as it is (--cpu-weight 0)"
        if not (self.ROOT / "cpu.shares").is_file():
            return "no cgroup v1 cpu hierarchy here: left as it is"
        try:
            if not self.PARENT.is_dir():
                self.PARENT.mkdir()
                self.made = True
            old = (self.PARENT / "cpu.shares").read_text().strip()
            new = str(1024 * self.processes)
            (self.PARENT / "cpu.shares").write_text(new)
        except OSError as exc:
            return f"left as it is ({self.PARENT}: {exc.strerror})"
        self.old = old
        return f"{self.PARENT}/cpu.shares {old} -> {new}"

    def wrap(self, cmd: list[str]) -> list[str]:
        """`cmd` started in the engine's cgroup (a shell moves itself there, then execs)."""
        if not self.active:
            return cmd
        # a move that fails leaves the command where it was, never stops it
        return ["sh", "-c", f'echo $$ 2>/dev/null > {self.PARENT}/cgroup.procs; exec "$@"', "sh",
                *cmd]

    def restore(self) -> None:
        if self.old is None:
            return
        with contextlib.suppress(OSError):
            (self.PARENT / "cpu.shares").write_text(self.old)
        if self.made:
            with contextlib.suppress(OSError):
                self.PARENT.rmdir()
        self.old = None


def containers_cpu_s() -> float | None:
    """CPU seconds used so far by everything in the engine's cgroup parent (the
    containers and BuildKit's steps), or None where it cannot be read."""
    with contextlib.suppress(OSError, ValueError):
        return int(Path("/sys/fs/cgroup/cpuacct/docker/cpuacct.usage").read_text()) / 1e9
    with contextlib.suppress(OSError, ValueError, StopIteration):
        stat = Path("/sys/fs/cgroup/docker/cpu.stat").read_text().split()
        return int(stat[stat.index("usage_usec") + 1]) / 1e6
    return None


def process_cpu_s(pid: int) -> float:
    """CPU seconds of a process and of its children it has waited for."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")


class Daemon:
    """dockerd, started here when none answers, and stopped at the end."""

    CONTAINERD_PID = Path("/var/run/docker/containerd/containerd.pid")

    def __init__(self, tools: Tools, state: Path, share: CpuShare) -> None:
        self.tools = tools
        self.state = state
        self.share = share
        self.pidfile = state / "dockerd.pid"
        self.logfile = state / "dockerd.log"
        self.pid = 0
        self._proc: subprocess.Popen[bytes] | None = None
        self._made_bridge = False

    def answers(self, timeout_s: float = 20) -> bool:
        try:
            return subprocess.run([self.tools.docker, "version", "--format", "{{.Server.Version}}"],
                                  capture_output=True, stdin=subprocess.DEVNULL, env=self.tools.env,
                                  timeout=timeout_s).returncode == 0
        except subprocess.TimeoutExpired:
            return False

    def ensure(self) -> bool:
        """True when this run started the daemon (and so must stop it)."""
        old = _pid_in(self.pidfile)
        if old and _comm(old) == "dockerd":
            # left running by an earlier run of this script that was killed: ours to stop
            log.info("adopting dockerd %d left by an earlier run (%s)", old, self.pidfile)
            self.pid = old
            if not self._wait_answer(60):
                raise Failure(f"dockerd {old} from {self.pidfile} does not answer; "
                              f"stop it (kill {old}) and run again")
            return True
        if old:
            log.info("removing stale pid file %s (pid %d is gone)", self.pidfile, old)
            self.pidfile.unlink(missing_ok=True)
        sock = None if os.environ.get("DOCKER_HOST") else "/var/run/docker.sock"
        if (_pings(sock) if sock and Path(sock).exists() else sock is None and self.answers()):
            log.info("using the Docker daemon that is already running")
            return False
        if self.tools.dockerd is None:
            raise Failure("no Docker daemon answers and dockerd is not installed")
        if os.geteuid() != 0:
            raise Failure("no Docker daemon answers; start one (or run as root so this "
                          "script can start dockerd)")
        cpid = _pid_in(self.CONTAINERD_PID)
        if cpid and _comm(cpid) != "containerd":
            log.info("removing stale pid file %s", self.CONTAINERD_PID)
            self.CONTAINERD_PID.unlink(missing_ok=True)
        self._made_bridge = not Path("/sys/class/net/docker0").exists()
        self.state.mkdir(parents=True, exist_ok=True)
        logf = open(self.logfile, "ab")  # noqa: SIM115 - the daemon keeps it
        self._proc = subprocess.Popen(self.share.wrap([self.tools.dockerd, "--pidfile",
                                                       str(self.pidfile)]),
                                      stdin=subprocess.DEVNULL, stdout=logf,
                                      stderr=subprocess.STDOUT, start_new_session=True)
        logf.close()
        self.pid = self._proc.pid
        if not self._wait_answer(60):
            self.stop()
            raise Failure(f"dockerd did not come up in 60 s; its log:{tail_of(self.logfile)}")
        log.info("started dockerd (pid %d, log %s)", self.pid, self.logfile)
        return True

    def _wait_answer(self, timeout_s: float) -> bool:
        # the daemon's own socket, asked every 20 ms (a `docker version` per try costs
        # more than the wait); a DOCKER_HOST elsewhere is asked through the CLI
        sock = None if os.environ.get("DOCKER_HOST") else "/var/run/docker.sock"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc is not None and self._proc.poll() is not None:
                return False
            if (_pings(sock) if sock else False) or (sock is None and self.answers(5)):
                return True
            time.sleep(0.02 if sock else 0.2)
        return False

    def stop(self) -> None:
        if not self.pid:
            return
        containerd = _pid_in(self.CONTAINERD_PID)
        try:
            log_at = self.logfile.stat().st_size
        except OSError:
            log_at = -1
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGTERM)
        # dockerd 20.10 logs "Daemon shutdown complete", then spends a second trying to
        # reach the containerd it has just stopped before it exits: once its shutdown is
        # complete (and containerd gone) that second is cut short
        deadline = time.monotonic() + 30
        while log_at >= 0 and time.monotonic() < deadline and not self._wait_gone(self.pid, 0.05):
            if self._shut_down(log_at) and not (containerd and _comm(containerd) == "containerd"):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGKILL)
                break
        if not self._wait_gone(self.pid, max(0.0, deadline - time.monotonic())):
            log.warning("dockerd %d did not stop in 30 s: killing it", self.pid)
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            self._wait_gone(self.pid, 10)
        # dockerd stops the containerd it started; after a kill it may be left over
        if containerd and _comm(containerd) == "containerd":
            with contextlib.suppress(ProcessLookupError):
                os.kill(containerd, signal.SIGTERM)
            self._wait_gone(containerd, 10)
        if self._proc is not None:
            self._proc.wait(timeout=5)
        self.pidfile.unlink(missing_ok=True)
        if self._made_bridge and Path("/sys/class/net/docker0").exists() and shutil.which("ip"):
            subprocess.run(["ip", "link", "delete", "docker0"], capture_output=True,
                           stdin=subprocess.DEVNULL, timeout=10)
        log.info("stopped dockerd %d", self.pid)
        self.pid = 0

    def _shut_down(self, log_at: int) -> bool:
        """The daemon's log says, past offset `log_at`, that its shutdown is complete."""
        try:
            with open(self.logfile, "rb") as f:
                f.seek(log_at)
                return b"Daemon shutdown complete" in f.read()
        except OSError:
            return False

    def _wait_gone(self, pid: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc is not None and pid == self._proc.pid:
                if self._proc.poll() is not None:
                    return True
            elif not Path(f"/proc/{pid}").exists() or _comm(pid) in ("", "zombie"):
                return True
            time.sleep(0.1)
        return False


# --- 3/4. images ----------------------------------------------------------------------

def image_exists(tools: Tools, ref: str) -> bool:
    return tools.d("image", "inspect", ref, timeout=30, check=False).returncode == 0


def upstream_or_local(tools: Tools, upstream: str, local: str, work: Path) -> str | None:
    """`upstream` when it is here or can be pulled, `local` when that was built earlier,
    else None (build it)."""
    if image_exists(tools, upstream):
        log.info("%s is here", upstream)
        return upstream
    with open(work / f"pull-{re.sub(r'[^A-Za-z0-9.-]+', '_', upstream)}.log", "a") as out:
        pulled = tools.d("pull", upstream, timeout=300, check=False, out=out).returncode == 0
    if pulled:
        log.info("pulled %s", upstream)
        return upstream
    if image_exists(tools, local):
        log.info("%s cannot be pulled; using %s, built by an earlier run", upstream, local)
        return local
    log.info("%s cannot be pulled (no registry); building %s", upstream, local)
    return None


def mmdebstrap_cmd(out: str) -> list[str]:
    """mmdebstrap of the local base (Debian with Python and venv, from apt's mirror) into
    `out` (a tarball's path, or - for stdout)."""
    suite = os_release().get("VERSION_CODENAME") or "bookworm"
    return ["mmdebstrap", "--quiet", "--variant=apt", f"--include={BASE_PACKAGES}",
            '--aptopt=Acquire::Check-Valid-Until "false"',
            # a throwaway tree that becomes an image: no fsync per unpacked file
            "--dpkgopt=force-unsafe-io",
            *(f"--dpkgopt=path-exclude=/usr/share/{d}/*" for d in ("man", "doc", "locale", "info")),
            "--dpkgopt=path-include=/usr/share/doc/*/copyright",
            suite, out, debian_mirror()]


IMPORT_CHANGES = ("--change", "ENV LANG=C.UTF-8", "--change", 'CMD ["python3"]')


class EarlyBase:
    """On a machine that never ran the engine and reaches no registry, the local base is
    certainly needed: mmdebstrap makes it into a tarball while apt installs the engine
    (the two are the longest steps of a cold run), and the tarball is imported once the
    daemon is up."""

    def __init__(self, work: Path) -> None:
        self.tarball = work / "base.tar"
        self.logpath = work / "base.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.t0 = 0.0

    @staticmethod
    def wanted() -> bool:
        if os.geteuid() != 0 or shutil.which("dockerd") or os.access("/usr/sbin/dockerd", os.X_OK):
            return False
        if Path("/var/lib/docker/image").is_dir() or Path("/etc/docker/daemon.json").exists():
            return False  # images may be here, or a registry mirror configured
        try:
            socket.getaddrinfo("registry-1.docker.io", 443)
        except OSError:
            return True
        return False

    def start(self) -> None:
        if shutil.which("mmdebstrap") is None:
            with open(self.tarball.parent / "apt.log", "a") as out:
                log.info("installing mmdebstrap (no registry here: the base is made locally)")
                apt_install(["mmdebstrap"], out)
        cmd = mmdebstrap_cmd(str(self.tarball))
        log.info("mmdebstrap %s into %s, beside the engine's install", cmd[-3], self.tarball)
        self.t0 = time.monotonic()
        with open(self.logpath, "w") as errf:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=errf,
                                         stderr=subprocess.STDOUT)

    def import_(self, tools: Tools, tag: str) -> None:
        assert self.proc is not None
        try:
            code = self.proc.wait(timeout=900)
        except subprocess.TimeoutExpired as exc:
            self.proc.kill()
            raise Failure("mmdebstrap did not finish in 900 s") from exc
        log.info("mmdebstrap done after %.1f s", time.monotonic() - self.t0)
        if code != 0:
            raise Failure(f"building the base image failed (mmdebstrap {code}):"
                          f"{tail_of(self.logpath)}")
        with open(self.tarball, "rb") as tar, open(self.logpath, "a") as errf:
            imp = subprocess.run([tools.docker, "import", *IMPORT_CHANGES, "-", tag], stdin=tar,
                                 stdout=errf, stderr=subprocess.STDOUT, env=tools.env,
                                 timeout=600)
        self.discard()
        if imp.returncode != 0:
            raise Failure(f"importing the base image failed:{tail_of(self.logpath)}")

    def discard(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.tarball.unlink(missing_ok=True)


def build_base(tools: Tools, tag: str, work: Path, early: EarlyBase | None = None) -> None:
    """A Debian base with Python and venv: mmdebstrap from apt's mirror, then docker import
    (of the tarball made beside the engine's install, where there is one)."""
    if early is not None and early.proc is not None:
        early.import_(tools, tag)
        return
    if shutil.which("mmdebstrap") is None:
        with open(work / "apt.log", "a") as out:
            log.info("installing mmdebstrap")
            apt_install(["mmdebstrap"], out)
    cmd = mmdebstrap_cmd("-")
    log.info("mmdebstrap %s from %s: %s", cmd[-3], cmd[-1], BASE_PACKAGES)
    with open(work / "base.log", "w") as errf:
        strap = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                 stderr=errf)
        assert strap.stdout is not None
        try:
            imp = subprocess.run([tools.docker, "import", *IMPORT_CHANGES, "-", tag],
                                 stdin=strap.stdout, stdout=errf, stderr=subprocess.STDOUT,
                                 env=tools.env, timeout=600)
        finally:
            strap.stdout.close()
            code = strap.wait(timeout=600)
    if code != 0 or imp.returncode != 0:
        raise Failure(f"building the base image failed (mmdebstrap {code}, import "
                      f"{imp.returncode}):{tail_of(work / 'base.log')}")


def start_broker_build(tools: Tools, tag: str, base: str, work: Path) -> subprocess.Popen[str]:
    logf = open(work / "broker-build.log", "w")  # noqa: SIM115 - closed by the caller's wait
    dockerfile = open(BROKER_DOCKERFILE, "rb")  # noqa: SIM115
    proc = subprocess.Popen([tools.docker, "build", "-t", tag, "--build-arg",
                             f"BASE_IMAGE={base}", "-"], stdin=dockerfile, stdout=logf,
                            stderr=subprocess.STDOUT, env=tools.env, text=True)
    dockerfile.close()
    logf.close()
    return proc


# The build context of docker/Dockerfile as docker/.dockerignore allows it: these paths
# less the patterns below. The digest of what is in them (and of the Dockerfile, the
# .dockerignore and the base image's id) is the project image's label: when the image
# carries the label of the current tree, nothing needs building.
CONTEXT_EXCLUDED_DIRS = ("__pycache__",)
CONTEXT_EXCLUDED_SUFFIXES = (".pyc", ".pyo")
CONTEXT_EXCLUDED_DIR_SUFFIXES = (".egg-info",)
KNOWN_EXCLUSIONS = {"**/__pycache__", "**/*.py[co]", "**/*.egg-info"}
INPUTS_LABEL = "org.fleettrack.ci.inputs"


def context_digest(base_id: str) -> str | None:
    """sha256 of the project image's inputs, or None when .dockerignore says something
    this reading does not follow (then the image is always built)."""
    ignore = ROOT / ".dockerignore"
    try:
        lines = [ln.strip() for ln in ignore.read_text().splitlines()]
    except OSError:
        return None
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines or lines[0] != "*":
        return None
    allowed = [ln[1:].rstrip("/") for ln in lines[1:] if ln.startswith("!")]
    if any(ln not in KNOWN_EXCLUSIONS for ln in lines[1:] if not ln.startswith("!")) or any(
            "*" in a or "?" in a or "[" in a for a in allowed):
        return None
    h = hashlib.sha256()
    for fixed in (DOCKERFILE, ignore):
        h.update(fixed.read_bytes())
    h.update(base_id.encode())
    for top in sorted(allowed):
        path = ROOT / top
        files = [path] if path.is_file() else sorted(
            f for f in path.rglob("*")
            if f.is_file() and not f.name.endswith(CONTEXT_EXCLUDED_SUFFIXES)
            and not any(part in CONTEXT_EXCLUDED_DIRS or part.endswith(
                CONTEXT_EXCLUDED_DIR_SUFFIXES) for part in f.relative_to(path).parts[:-1]))
        for f in files:
            rel = f.relative_to(ROOT).as_posix()
            h.update(f"{rel}\0{f.stat().st_mode & 0o111:o}\0{f.stat().st_size}\0".encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def image_label(tools: Tools, ref: str, label: str) -> str | None:
    done = tools.d("image", "inspect", "-f", f'{{{{index .Config.Labels "{label}"}}}}', ref,
                   timeout=30, check=False)
    return done.stdout.strip() if done.returncode == 0 else None


def build_project(tools: Tools, base: str, work: Path, report: Report) -> None:
    base_id = tools.d("image", "inspect", "-f", "{{.Id}}", base, timeout=30).stdout.strip()
    digest = context_digest(base_id)
    if digest is not None and image_label(tools, IMAGE, INPUTS_LABEL) == digest:
        log.info("%s is up to date (inputs %s, base %s): not built", IMAGE, digest[:12],
                 base_id[7:19])
        report.figures["project_image_built"] = False
        return
    cmd = ["build", "--progress=plain", "-f", str(DOCKERFILE), "-t", IMAGE,
           "--build-arg", f"PYTHON_IMAGE={base}"]
    if digest is not None:
        cmd += ["--label", f"{INPUTS_LABEL}={digest}"]
    cert = os.environ.get("PIP_CERT")
    if cert and Path(cert).is_file():
        cmd += ["--secret", f"id=pip-cert,src={cert}"]
    with open(work / "build.log", "w") as out:
        done = tools.d(*cmd, str(ROOT), timeout=900, check=False, out=out)
    if done.returncode != 0:
        raise Failure(f"docker build failed ({work / 'build.log'}):{tail_of(work / 'build.log')}")
    text = (work / "build.log").read_text(errors="replace")
    steps = re.findall(r"^#\d+ \[(?!internal)([^\]]+)\] .*?$", text, re.M)
    cached = text.count(" CACHED")
    slow = sorted(((float(s), n) for n, s in re.findall(
        r"^#(\d+) DONE (\d+\.\d+)s$", text, re.M)), reverse=True)[:3]
    report.figures["project_image_built"] = True
    log.info("built %s (%d steps, %d cached; longest: %s)", IMAGE, len(set(steps)), cached,
             ", ".join(f"#{n} {t:.1f} s" for t, n in slow))


def check_image_size(tools: Tools, report: Report) -> None:
    size_mb = int(tools.d("image", "inspect", "-f", "{{.Size}}", IMAGE).stdout.strip()) / 1e6
    report.figures["image_mb"] = round(size_mb, 1)
    report.check("image size", size_mb <= MAX_IMAGE_MB, f"{size_mb:.0f} MB (<= {MAX_IMAGE_MB:.0f})")


def check_image_tools(tools: Tools, report: Report) -> None:
    """No compiler, linker or assembler and no secret in the final stage (a container of
    the image, run beside the first flight)."""
    probe = "; ".join(f"command -v {t}" for t in BUILD_TOOLS)
    found = tools.d("run", "--rm", "--network", "none", "--entrypoint", "sh", IMAGE, "-c",
                    f"{probe}; ls /run/secrets 2>/dev/null; true").stdout.split()
    report.check("no build tools or secrets in the image", not found,
                 "none of " + ", ".join(BUILD_TOOLS) if not found else " ".join(found))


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

    def env(self, **settings: str) -> dict[str, str]:
        env = {k: v for k, v in self.tools.env.items() if k not in compose_variables()}
        env.update(IMAGE=IMAGE, PYTHON_IMAGE=self.base_image, MQTT_IMAGE=self.broker_image,
                   RUNS_VOLUME=self.runs_volume, MQTT_HOST_PORT=str(self.mqtt_port), GCS="none",
                   FLEET=FLEET, WAIT_FOLLOWERS="90")
        env.update(settings)
        return env

    def cmd(self, *args: str) -> list[str]:
        return list(self.tools.wrap([*self.tools.compose, "-p", self.project, "-f",
                                     str(COMPOSE_FILE), *args]))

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
        self._cmd = [tools.docker, "exec", broker_container, "mosquitto_sub", "-h", "127.0.0.1",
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
                        out.write(f"{time.time() - _T0_WALL:.3f} {topic} t={t_s:.2f}\n")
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

    from fleettrack.core.follower import ring_neighbours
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
    sel = t >= 3.0  # past the filters' start-up
    err = np.linalg.norm(run.est_x[sel, :, :2] - run.truth[sel, None, :2], axis=-1)
    others = {i + 1: float(np.sqrt(np.nanmean(err[:, i] ** 2))) for i in range(n)
              if i + 1 != stopped}
    worst = max(others.items(), key=lambda kv: kv[1])
    report.figures["run2_rmse_others_m"] = {k: round(v, 3) for k, v in others.items()}
    report.check("run 2 the others keep tracking", worst[1] < 1.0,
                 f"worst RMSE from t=3 s: UAV-{worst[0]} {worst[1]:.3f} m")


# --- the whole story ------------------------------------------------------------------------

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
                              tools, report)]
    paper = Compose(tools, base, broker, work, PROJECT, RUNS_VOLUME)
    restart = Compose(tools, base, broker, work, PROJECT_RESTART, RUNS_VOLUME_RESTART)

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
            # run 2 comes up as soon as run 1's flight is over, beside its scoring and teardown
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
            # run 2 comes up once run 1's flight is over (beside its scoring and teardown)
            # or, with --run2-at joined, once its start-up is over (beside its flight)
            while not up.joined.wait(0.5):
                if ABORT.is_set():
                    raise Failure("run 1 stopped")
            prepare_next()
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
        if not started_next:
            start_next()  # run 2 is flown even when run 1 failed
        up.kill()
        compose.down(env)
        report.mark("run 1: taken down")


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
    ap.add_argument("--run2-at", choices=("flown", "joined"), default="flown",
                    help="when run 2 comes up: once run 1's flight is over (default: the "
                    "flights never share the CPU) or once run 1's followers have all "
                    "joined (its start-up beside run 1's flight; as quick at load 9-12)")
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
    handler.setFormatter(_Elapsed())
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
            left = leftovers(tools)
            if left:
                remove_leftovers(tools)
            report.check("nothing left behind (containers, networks, volumes)", not left,
                         "none" if not left else " ".join(left))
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
