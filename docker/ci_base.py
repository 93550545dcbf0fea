"""docker-test's common parts: constants, the report, running commands (see ci.py)."""

from __future__ import annotations

import contextlib
import logging
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COMPOSE_FILE = ROOT / "docker" / "compose.yaml"
DIRECT_FILE = ROOT / "docker" / "compose.direct.yaml"  # run 2's overlay: direct links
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

class Elapsed(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"[{record.created - T0_WALL:6.1f} s] {record.getMessage()}"


T0_WALL = time.time()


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
    """The first Debian archive apt is configured with (deb822 or one-line sources);
    RuntimeError, naming what to configure, when there is none."""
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
    raise RuntimeError("no Debian archive in /etc/apt/sources.list or sources.list.d: "
                       "configure apt with one (the base image is built from it)")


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
        self.timeline_s[name] = round(time.time() - T0_WALL, 2)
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


