"""docker-test's tools and Docker daemon (steps 1 and 2 of ci.py)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from ci_base import (
    Failure,
    log,
    run,
    tail_of,
)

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


