"""docker/: the compose file describes the fleet, and its commands fly it.

The fast, engine-less checks: the image is not built and no container runs
here (`make docker-test`, docker/ci.py, does that with a real engine). What can
fail without one:

(a) `docker-compose config` accepts docker/compose.yaml, and the fleet it
    describes is the right one (services, commands, one network, the runs
    volume, healthchecks), with the defaults and with overrides;
(b) every service's command, taken from the file as compose interpolates it,
    is started natively on loopback through docker/entrypoint.sh, in shuffled
    order: the run's tlog must score like a healthy fleet, the entry point
    must have written the same score, and a companion that starts after the
    simulator must show as joined late.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from fleettrack.cli import main
from fleettrack.evaluation.runlog import load_run, score_run
from fleettrack.launcher import free_base_port
from fleettrack.mavlink import codec as mc
from fleettrack.mavlink import ids
from fleettrack.ports import PortPlan

try:
    import yaml
except ImportError:  # pragma: no cover - PyYAML comes with amqtt
    yaml = None

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
ENTRYPOINT = DOCKER / "entrypoint.sh"
DOCKERFILE = DOCKER / "Dockerfile"
N = 8
UAVS = [f"uav{i}" for i in range(1, N + 1)]
FLEET_SERVICES = ["sim", *UAVS, "mosquitto"]
# the native launcher's defaults, as the compose file must spell them
DEFAULTS = {
    "SCENARIO": "scenarios/paper.toml",
    "SPEED": "10",
    "DURATION": "120",
    "FLEET": "default",
    "MQTT_URL": "mqtt://mosquitto:1883",
    "BASE_PORT": "15000",
    "REALTIME": "0",
    "RTPRIO": "0",
}
# compose value -> native value, for the options that name hosts
HOST_OPTIONS = {"--bind": "0.0.0.0", "--sim-host": "sim", "--uav-host": "uav{id}"}

needs_yaml = pytest.mark.skipif(yaml is None, reason="PyYAML is not installed")


# --- compose, as compose reads it ---------------------------------------------------

_VAR = re.compile(r"\$(?:(\$)|\{(\w+)(?:(:?[-?])([^}]*))?\}|(\w+))")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable substitution: $$, $VAR, ${VAR}, ${VAR:-d}, ${VAR-d}, ${VAR:?e}."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match[str]) -> str:
        if m.group(1):
            return "$"
        name, op, arg = m.group(2) or m.group(5), m.group(3), m.group(4)
        v = env.get(name)
        if op == ":-":
            return v if v else arg
        if op == "-":
            return arg if v is None else v
        if op in (":?", "?") and not v:
            raise ValueError(f"{name}: {arg}")
        return v or ""

    return _VAR.sub(sub, value)


def compose_variables() -> set[str]:
    return {m.group(2) or m.group(5) for m in _VAR.finditer(COMPOSE.read_text()) if not m.group(1)}


def load_compose(env: dict[str, str] | None = None) -> dict:
    assert yaml is not None
    return interpolate(yaml.safe_load(COMPOSE.read_text()), env or {})


def options(argv: list[str]) -> dict[str, str]:
    return {a: b for a, b in zip(argv, argv[1:], strict=False)
            if a.startswith("--") and not b.startswith("--")}


def networks_of(svc: dict) -> set[str]:
    nets = svc.get("networks", ["default"])
    return set(nets if isinstance(nets, list) else nets.keys())


def mount_targets(svc: dict) -> set[str]:
    out = set()
    for v in svc.get("volumes", []):
        if isinstance(v, dict):
            out.add(v["target"])
        else:
            parts = str(v).split(":")
            out.add(parts[1] if len(parts) > 1 else parts[0])
    return out


def check_fleet(cfg: dict, expect: dict[str, str], uavs: list[str] = UAVS) -> None:
    """The fleet compose describes: what every service runs, and how they meet."""
    fleet_services = ["sim", *uavs, "mosquitto"]
    services = cfg["services"]
    assert set(fleet_services) <= set(services), sorted(services)
    sim = services["sim"]
    argv = [str(a) for a in sim["command"]]
    assert argv[:3] == ["python", "-m", "sim"], argv
    so = options(argv)
    assert so["--scenario"] == expect["SCENARIO"]
    assert so["--base-port"] == expect["BASE_PORT"]
    assert float(so["--speed"]) == float(expect["SPEED"])
    assert float(so["--duration"]) == float(expect["DURATION"])
    assert so["--fleet"] == expect["FLEET"]
    assert so["--realtime"] == expect["REALTIME"]
    assert so["--mqtt"] == expect["MQTT_URL"]
    assert so["--bind"] == "0.0.0.0"
    assert so["--uav-host"] == "uav{id}"
    assert so["--gcs"] == "none" or so["--gcs"].startswith("udp:")
    out = so["--out"]
    assert out.startswith("/runs/"), out
    # the entry point scores the run the simulator wrote
    assert sim["environment"]["SCORE_RUN"] == out
    assert set(uavs) | {"mosquitto"} == set(sim["depends_on"]), sim.get("depends_on")
    assert sorted(n for n in services if n.startswith("uav")) == sorted(uavs)
    for i, name in enumerate(uavs, start=1):
        argv = [str(a) for a in services[name]["command"]]
        assert argv[:3] == ["python", "-m", "companion"], (name, argv)
        co = options(argv)
        assert co["--id"] == str(i), (name, argv)
        assert co["--sim-host"] == "sim"
        assert co["--bind"] == "0.0.0.0"
        for opt in ("--scenario", "--base-port", "--mqtt", "--fleet", "--realtime"):
            assert co[opt] == so[opt], (name, opt, co[opt], so[opt])
        assert co["--stats"] == f"{out}/uav{i}-stats.json"
    # the broker the fleet is pointed at: its users and ACL from the env file every fleet
    # process gets too (docker/broker-start.sh), no password in any command
    mosquitto = services["mosquitto"]
    assert str(mosquitto["image"]).startswith("eclipse-mosquitto")
    assert [str(a) for a in mosquitto["command"]] == ["sh", "/fleettrack/broker-start.sh"]
    assert any(str(v).endswith("broker-start.sh:/fleettrack/broker-start.sh:ro")
               or (isinstance(v, dict) and v.get("target") == "/fleettrack/broker-start.sh")
               for v in mosquitto["volumes"]), mosquitto["volumes"]
    # (the file's env_file; `docker-compose config` shows what it read from it instead)
    env_files = {name: services[name].get("env_file") or
                 sorted(k for k in services[name].get("environment", {}) if "MQTT" in k)
                 for name in ["mosquitto", "sim", *uavs]}
    assert len({str(v) for v in env_files.values()}) == 1 and all(env_files.values()), env_files
    for name in fleet_services:
        assert "PASSWORD" not in " ".join(str(a) for a in services[name]["command"]).upper()
    # one network for all; outputs on the runs volume; every process has a healthcheck
    nets = {name: networks_of(services[name]) for name in fleet_services}
    assert len(set().union(*nets.values())) == 1, nets
    assert all(len(n) == 1 for n in nets.values()), nets
    assert set().union(*nets.values()) <= set(cfg.get("networks") or {"default": None})
    for name in ["sim", *uavs]:
        assert "/runs" in mount_targets(services[name]), (name, services[name].get("volumes"))
    # real-time priority is a setting: the rtprio limit the engine must be able to set
    for name in ["sim", *uavs]:
        ulimits = services[name].get("ulimits") or {}
        rtprio = ulimits.get("rtprio", 0)
        rtprio = rtprio.get("hard", 0) if isinstance(rtprio, dict) else rtprio
        assert str(rtprio) == expect.get("RTPRIO", "0"), (name, ulimits)
    for name in fleet_services:
        hc = services[name].get("healthcheck")
        assert hc and not hc.get("disable") and hc["test"][0] in ("CMD", "CMD-SHELL"), (name, hc)


def find_compose() -> list[str] | None:
    exe = shutil.which("docker-compose")
    if exe:
        return [exe]
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True,
                                 timeout=30).returncode == 0:
        return [docker, "compose"]
    return None


def compose_config(env_over: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    cmd = find_compose()
    if cmd is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is required in CI (apt-get install docker-compose)")
        pytest.skip("docker-compose is not installed")
    env = {k: v for k, v in os.environ.items() if k not in compose_variables()}
    env.update(env_over)
    if "MQTT_ENV" not in env:  # the env file a bring-up writes (compose reads it in)
        import atexit
        import tempfile

        from tools.compose import write_mqtt_env

        where = tempfile.mkdtemp(prefix="compose-env-")
        atexit.register(shutil.rmtree, where, True)
        env["MQTT_ENV"] = str(write_mqtt_env(Path(where) / "mqtt.env"))
    files = ["-f", str(COMPOSE), *(["-f", str(DIRECT)] if env.pop("_OVERLAY", None) else [])]
    return subprocess.run([*cmd, *files, "config", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)


# --- (a) the file ----------------------------------------------------------------

@needs_yaml
def test_compose_file_describes_the_fleet() -> None:
    check_fleet(load_compose(), DEFAULTS)
    text = COMPOSE.read_text()
    for var, default in DEFAULTS.items():
        assert f"${{{var}:-{default}}}" in text, var
    # the eight companions share one definition
    assert "x-companion: &companion" in text
    assert text.count("<<: *companion") == N
    assert (ROOT / DEFAULTS["SCENARIO"]).is_file()


@needs_yaml
def test_compose_file_follows_the_environment() -> None:
    env = {"SCENARIO": "scenarios/nominal.toml", "SPEED": "2.5", "DURATION": "30",
           "FLEET": "blue", "MQTT_URL": "mqtt://broker.example:1883", "BASE_PORT": "16000",
           "RUN": "r7", "REALTIME": "10", "RTPRIO": "99"}
    cfg = load_compose(env)
    check_fleet(cfg, env)
    assert options(cfg["services"]["sim"]["command"])["--out"] == "/runs/r7"
    # what CI sets where the upstream images cannot be pulled (docker/ci.py)
    cfg = load_compose({"IMAGE": "fleettrack:ci", "PYTHON_IMAGE": "local/python:bookworm",
                        "MQTT_IMAGE": "local/mosquitto", "RUNS_VOLUME": "ci-runs"})
    assert cfg["services"]["sim"]["image"] == "fleettrack:ci"
    assert cfg["services"]["sim"]["build"]["args"]["PYTHON_IMAGE"] == "local/python:bookworm"
    assert cfg["services"]["mosquitto"]["image"] == "local/mosquitto"
    assert cfg["volumes"]["runs"]["name"] == "ci-runs"
    # and what a user gets without any of it
    cfg = load_compose({})
    assert cfg["services"]["uav1"]["build"]["args"]["PYTHON_IMAGE"] == "python:3.11-slim"
    assert cfg["volumes"]["runs"]["name"] == "fleettrack-runs"


@pytest.mark.slow  # runs docker-compose, a Python program (~1.5 s)
@pytest.mark.io
def test_docker_compose_config_accepts_it() -> None:
    done = compose_config({}, "-q")
    assert done.returncode == 0, done.stderr
    listed = compose_config({}, "--services")
    assert listed.returncode == 0, listed.stderr
    assert set(FLEET_SERVICES) <= set(listed.stdout.split()), listed.stdout
    if yaml is None:
        return
    done = compose_config({})
    assert done.returncode == 0, done.stderr
    check_fleet(interpolate(yaml.safe_load(done.stdout), {}), DEFAULTS)
    env = {"SCENARIO": "scenarios/bias.toml", "SPEED": "1", "DURATION": "60", "FLEET": "red",
           "MQTT_URL": "mqtt://mosquitto:1883", "BASE_PORT": "17000", "RUNS": "../runs",
           "GCS": "none", "REALTIME": "10", "RTPRIO": "50"}
    done = compose_config(env)
    assert done.returncode == 0, done.stderr
    cfg = interpolate(yaml.safe_load(done.stdout), {})
    check_fleet(cfg, env)
    # a path for RUNS bind-mounts it (relative to docker/) instead of the named volume
    vols = cfg["services"]["sim"]["volumes"]
    sources = [v["source"] if isinstance(v, dict) else str(v).split(":")[0] for v in vols]
    assert str(ROOT / "runs") in sources, vols
    assert options(cfg["services"]["sim"]["command"])["--gcs"] == "none"
    # the direct-links overlay, laid over it as a user does: fixed addresses, the fleet file
    done = compose_config({"_OVERLAY": "1"})
    assert done.returncode == 0, done.stderr
    cfg = yaml.safe_load(done.stdout)
    uav5 = cfg["services"]["uav5"]
    assert uav5["networks"]["fleet"]["ipv4_address"] == "172.31.250.15"
    assert options([str(a) for a in uav5["command"]])["--links"] == "direct"
    assert any(str(DIRECT_FLEET) in str(v) for v in uav5["volumes"]), uav5["volumes"]
    assert "/runs" in mount_targets(uav5)  # the hub file's mounts kept


def test_the_committed_file_is_the_generators_output(tmp_path: Path) -> None:
    from tools.compose import render

    assert render(N).encode() == COMPOSE.read_bytes()
    out = tmp_path / "compose.yaml"
    assert main(["compose", "--uavs", str(N), "--out", str(out)]) == 0
    assert out.read_bytes() == COMPOSE.read_bytes()


@needs_yaml
@pytest.mark.parametrize("n", [3, 16, 32, 99])
def test_the_generated_file_describes_a_fleet_of_n(n: int) -> None:
    from tools.compose import render

    cfg = interpolate(yaml.safe_load(render(n)), {})
    check_fleet(cfg, DEFAULTS, [f"uav{i}" for i in range(1, n + 1)])
    # each companion's healthcheck sees its own port, whatever its id (one per container)
    test = [str(a) for a in cfg["services"][f"uav{n}"]["healthcheck"]["test"]]
    assert test[:3] == ["CMD", "python", "-c"]
    port = 20000
    own = PortPlan(port).companion(n)
    code = test[3].replace("open('/proc/net/udp').readlines()[1:]", "LINES").replace(
        "b = 15000", f"b = {port}")
    for bound, healthy in (([own], 0), ([own + 1000], 1)):
        lines = [f"0: 00000000:{p:04X} 00000000:0000" for p in bound]
        with pytest.raises(SystemExit) as exit_:
            exec(code, {"LINES": lines})  # noqa: S102 - the file's own check, on given lines
        assert exit_.value.code == healthy, (n, bound)


DIRECT = DOCKER / "compose.direct.yaml"
DIRECT_FLEET = DOCKER / "fleet-direct.toml"


def test_the_direct_overlay_is_the_generators_output(tmp_path: Path) -> None:
    from tools.compose import render_direct

    overlay, fleet = render_direct(N)
    assert overlay.encode() == DIRECT.read_bytes()
    assert fleet.encode() == DIRECT_FLEET.read_bytes()
    out = tmp_path / "compose.direct.yaml"
    assert main(["compose", "--direct", "--uavs", str(N), "--out", str(out)]) == 0
    assert out.read_bytes() == DIRECT.read_bytes()
    assert (tmp_path / "fleet-direct.toml").read_bytes() == DIRECT_FLEET.read_bytes()


@needs_yaml
@pytest.mark.parametrize("n", [N, 99])
def test_the_direct_overlay_puts_each_member_at_its_fleet_file_address(n: int) -> None:
    import ipaddress

    from fleettrack.fleetfile import parse_fleet
    from tools.compose import render, render_direct

    text, fleet_toml = render_direct(n)
    import tomllib

    fleet = parse_fleet(tomllib.loads(fleet_toml), n)
    overlay = interpolate(yaml.safe_load(text), {})
    base = interpolate(yaml.safe_load(render(n)), {})
    ipam = overlay["networks"]["fleet"]["ipam"]["config"][0]
    subnet, dynamic = (ipaddress.ip_network(ipam[k]) for k in ("subnet", "ip_range"))
    plan = PortPlan(int(DEFAULTS["BASE_PORT"]))
    assert fleet.recorder == (str(subnet[200]), plan.hub)
    seen = set()
    for name in ["sim", *(f"uav{i}" for i in range(1, n + 1))]:
        svc = overlay["services"][name]
        addr = svc["networks"]["fleet"]["ipv4_address"]
        ip = ipaddress.ip_address(addr)
        # fixed, one each, in the subnet, never where the engine hands out addresses
        assert ip in subnet and ip not in dynamic and ip != subnet[1] and addr not in seen
        seen.add(addr)
        expect = fleet.recorder if name == "sim" else fleet.members[int(name[3:])]
        assert addr == expect[0], name
        if name != "sim":
            assert expect[1] == plan.companion(int(name[3:]))
        cmd = [str(a) for a in svc["command"]]
        opts = options(cmd)
        assert opts["--links"] == "direct" and opts["--fleet-file"] in mount_targets(svc)
        # the hub file's command, with the two options added: the overlay cannot drift
        k = cmd.index("--links")
        assert cmd[:k] + cmd[k + 4:] == [str(a) for a in base["services"][name]["command"]]
    assert set(overlay["services"]) == {"sim", *(f"uav{i}" for i in range(1, n + 1))}


def test_compose_direct_refuses_what_it_cannot_write(capsys: pytest.CaptureFixture[str],
                                                    tmp_path: Path) -> None:
    out = str(tmp_path / "o.yaml")
    for argv, what in ((["--direct"], "--direct writes two files"),
                       (["--direct", "--direct-subnet", "10.1.2.0/25", "--out", out],
                        "smaller than a /24"),
                       (["--direct", "--direct-subnet", "nonsense", "--out", out],
                        "is not an IPv4 network")):
        assert main(["compose", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0], err


def test_compose_mqtt_env_writes_fresh_private_passwords(tmp_path: Path) -> None:
    from fleettrack.telemetry.credentials import resolve_credentials
    from tools.compose import VIEWER_PASSWORD_ENV

    env_file = tmp_path / "mqtt.env"
    seen = []
    for _ in range(2):  # each bring-up: new passwords, the file replaced, 0600
        assert main(["compose", "--mqtt-env", str(env_file)]) == 0
        assert env_file.stat().st_mode & 0o777 == 0o600
        env = dict(line.split("=", 1) for line in env_file.read_text().splitlines()
                   if line and not line.startswith("#"))
        fleet = resolve_credentials(None, env)  # as every fleet process reads it
        assert fleet is not None and fleet.username == "fleet"
        assert len(fleet.password) >= 40 and len(env[VIEWER_PASSWORD_ENV]) >= 40
        assert fleet.password != env[VIEWER_PASSWORD_ENV]
        seen.append(fleet.password)
    assert seen[0] != seen[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mqtt.env"]  # no temporary left


def test_compose_refuses_a_fleet_without_ids(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compose", "--uavs", "100"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--uavs must be 3..99" in err[0], err


@pytest.mark.io
def test_image_build_files() -> None:
    text = DOCKERFILE.read_text()
    # the engine's built-in Dockerfile syntax: a `# syntax=` line would pull a frontend
    assert not re.search(r"^#\s*syntax\s*=", text, re.M | re.I)
    stages = re.findall(r"^FROM\s+(\S+)(?:\s+AS\s+(\w+))?", text, re.M | re.I)
    assert [name for _, name in stages] == ["requirements", "deps", "project", ""], stages
    assert "ARG PYTHON_IMAGE=python:3.11-slim" in text
    assert "pip wheel" in text and "--no-index" in text
    final = text[text.rindex("\nFROM "):]
    assert "build-essential" not in final
    # the dependency layer mounts the deps stage alone, so a code change leaves it cached;
    # the project layer after it is the only one a code change rebuilds
    runs = re.findall(r"^RUN (.*?)(?<!\\)$", final, re.M | re.S)
    deps_run, project_run = [r for r in runs if "--mount" in r]
    assert "from=deps" in deps_run and "from=project" not in deps_run
    assert "pins.txt" in deps_run  # the image lock's pins (docker/split_lock.py)
    assert "from=project" in project_run and "--no-deps" in project_run
    # the deps stage sees the requirement lists only (no source, not even pyproject.toml):
    # its cache survives code edits and edits of pyproject.toml that keep the requirements
    deps_stage = text[text.index(" AS deps"):text.index(" AS project")]
    assert re.findall(r"^COPY\s+(.+)$", deps_stage, re.M) == ["--from=requirements /req/ /wheels/"]
    # every download is checked against the lock's hashes (requirements/image.txt)
    assert deps_stage.count("--require-hashes") == 3, deps_stage
    # a CA bundle reaches the builder's pip as a build secret, never the final stage
    assert "type=secret,id=pip-cert" in text[:text.rindex("\nFROM ")]
    assert "secret" not in final and "PIP_CERT" not in final
    for needle in ("USER fleet", "WORKDIR /app", "COPY scenarios", 'VOLUME ["/runs"]'):
        assert needle in final, needle
    # every COPY from the context names something that exists and .dockerignore lets in
    allowed = [line[1:].rstrip("/") for line in (ROOT / ".dockerignore").read_text().splitlines()
               if line.startswith("!")]
    copies = re.findall(r"^COPY[ \t]+(?!--from)(?:--\S+[ \t]+)*((?:\S+[ \t]+)+)\S+$", text,
                        re.M)
    assert any("requirements/image.txt" in c for c in copies), copies
    for src in (s for c in copies for s in c.split()):
        assert (ROOT / src).exists(), src
        assert any(src == a or src.startswith(a + "/") for a in allowed), src
    broker = (DOCKER / "broker.Dockerfile").read_text()
    assert re.search(r"^ARG BASE_IMAGE=", broker, re.M) and "mosquitto-clients" in broker
    assert os.access(ENTRYPOINT, os.X_OK)
    assert subprocess.run(["sh", "-n", str(ENTRYPOINT)], timeout=10).returncode == 0


# --- (b) the commands, natively ----------------------------------------------------

def _udp_ports_bound() -> set[int]:
    ports = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        ports |= {int(line.split()[1].rsplit(":", 1)[1], 16) for line in lines}
    return ports


def _child_env(pycache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("SCORE_RUN", "PYTHONDONTWRITEBYTECODE")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    # bytecode outside the checkout, shared by the processes (as pip's .pyc in the image)
    env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


class NativeFleet:
    """The compose services' commands as processes on 127.0.0.1."""

    def __init__(self, tmp_path: Path, env_over: dict[str, str], mqtt_url: str | None,
                 pycache: Path) -> None:
        self.tmp = tmp_path
        self.pycache = pycache
        self.runs = tmp_path / "runs"
        self.runs.mkdir()
        (tmp_path / "logs").mkdir()
        self.base = free_base_port(N)
        self.tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tap.bind(("127.0.0.1", 0))
        self.tap.setblocking(False)
        self.gcs_datagrams = 0
        self.sim_time_s = 0.0
        self._codec = mc.Codec(ids.GROUND_SYSTEM, 191)
        env = {"BASE_PORT": str(self.base), "GCS": f"udp:127.0.0.1:{self.tap.getsockname()[1]}",
               "MQTT_URL": mqtt_url or "none", **env_over}
        self.cfg = load_compose(env)
        self.services = self.cfg["services"]
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: list[Any] = []

    def _path(self, arg: str) -> str:
        if arg == "/runs" or arg.startswith("/runs/"):
            return str(self.runs) + arg[len("/runs"):]
        return arg

    def _program(self, argv: list[str]) -> list[str]:
        if argv[0] == "python":
            return [sys.executable, *argv[1:]]
        if argv[0] == "fleettrack":
            return [sys.executable, "-m", "fleettrack", *argv[1:]]
        raise AssertionError(f"unexpected program {argv[0]!r}")

    def argv(self, name: str) -> list[str]:
        compose_argv = [str(a) for a in self.services[name]["command"]]
        out: list[str] = []
        i = 0
        while i < len(compose_argv):
            a = compose_argv[i]
            if a in HOST_OPTIONS:
                assert compose_argv[i + 1] == HOST_OPTIONS[a], (name, a, compose_argv[i + 1])
                out += [a, "127.0.0.1"]
                i += 2
            else:
                out.append(self._path(a))
                i += 1
        return self._program(out)

    def env(self, name: str) -> dict[str, str]:
        env = _child_env(self.pycache)
        env["PYTHON"] = sys.executable
        for k, v in (self.services[name].get("environment") or {}).items():
            env[k] = self._path(str(v))
        return env

    def start(self, name: str) -> subprocess.Popen[bytes]:
        log = open(self.tmp / "logs" / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop()
        self._logs.append(log)
        p = subprocess.Popen(["sh", str(ENTRYPOINT), *self.argv(name)], cwd=ROOT,
                             env=self.env(name), stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True)
        self.procs[name] = p
        return p

    def start_shuffled(self, names: list[str], rng: random.Random) -> None:
        order = list(names)
        rng.shuffle(order)
        for name in order:
            self.start(name)
            time.sleep(rng.uniform(0.0, 0.3))

    def healthcheck(self, name: str) -> int:
        test = [str(a) for a in self.services[name]["healthcheck"]["test"]]
        assert test[0] == "CMD", test
        return subprocess.run(self._program(test[1:]), timeout=20,
                              capture_output=True).returncode

    def poll_tap(self) -> None:
        while True:
            try:
                data = self.tap.recv(65536)
            except OSError:
                return
            self.gcs_datagrams += 1
            for m in self._codec.decode(data):
                if (m.get_type() == "GLOBAL_POSITION_INT"
                        and m.get_srcSystem() == ids.TARGET_SYSTEM):
                    self.sim_time_s = max(self.sim_time_s, m.time_boot_ms / 1000.0)

    def wait_until(self, what: str, cond: Any, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            self.poll_tap()
            dead = {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}
            if time.monotonic() > deadline or (dead and what != "the simulator to finish"):
                raise AssertionError(f"timed out waiting for {what} (exited: {dead})\n"
                                     + self.tails())
            time.sleep(0.05)

    def wait_sim(self, timeout_s: float) -> int:
        sim = self.procs["sim"]
        self.wait_until("the simulator to finish", lambda: sim.poll() is not None, timeout_s)
        self.poll_tap()
        return int(sim.returncode)

    def companion_ports_bound(self, names: list[str]) -> bool:
        bound = _udp_ports_bound()
        return all(self.base + 20 + int(n[3:]) in bound for n in names)

    def stop(self, grace_s: float = 5.0) -> dict[str, int]:
        """SIGTERM every entry point (as `docker compose stop` does), SIGKILL stragglers."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                codes[name] = p.wait(timeout=5)
        for log in self._logs:
            log.close()
        self.tap.close()
        return codes

    def tails(self, n: int = 1500) -> str:
        out = []
        for path in sorted((self.tmp / "logs").glob("*.log")):
            text = path.read_text(errors="replace")
            out.append(f"--- {path.name}\n{text[-n:]}")
        return "\n".join(out)


@pytest.fixture(scope="module")
def pycache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Bytecode for the fleet's processes, compiled once instead of by each of them."""
    path = tmp_path_factory.mktemp("pycache")
    subprocess.run([sys.executable, "-c", "import companion.node, sim.ground, tools.score, "
                    "fleettrack.evaluation.runlog"], cwd=ROOT, env=_child_env(path), timeout=60,
                   check=True)
    return path


@pytest.fixture
def mqtt_url() -> Any:
    """A real mosquitto on a free loopback port when the binary exists, else no MQTT."""
    from fleettrack.telemetry.broker import MosquittoProcess, find_mosquitto

    if find_mosquitto() is None:
        yield None
        return
    broker = MosquittoProcess().start()
    try:
        yield broker.url
    finally:
        broker.stop()


def _score(fleet: NativeFleet) -> tuple[dict, dict]:
    run_dir = fleet.runs / "latest"
    tlog = run_dir / "run.tlog"
    assert tlog.is_file(), fleet.tails()
    summary = score_run(load_run(tlog))
    written = run_dir / "score.json"
    assert written.is_file(), "the entry point did not score the run\n" + fleet.tails()
    return summary, json.loads(written.read_text())


def _assert_tracks(summary: dict, limit_m: float = 1.0) -> None:
    assert summary["missing"] == []
    assert sorted(summary["joined"], key=int) == [str(i) for i in range(1, N + 1)]
    rmse = {u["id"]: u["rmse_estimate_m"] for u in summary["uavs"]}
    assert all(v < limit_m for v in rmse.values()), rmse


@needs_yaml
@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(240)
@pytest.mark.skipif(not Path("/proc/net/udp").exists(), reason="needs Linux /proc/net/udp")
def test_compose_commands_fly_the_fleet_natively(tmp_path: Path, mqtt_url: str | None,
                                                 pycache: Path) -> None:
    fleet = NativeFleet(tmp_path, {"DURATION": "25", "SPEED": "10", "WAIT_FOLLOWERS": "30"},
                        mqtt_url, pycache)
    names = ["sim", *UAVS]
    assert fleet.healthcheck("sim") == 1 and fleet.healthcheck("uav1") == 1  # nothing bound yet
    try:
        fleet.start_shuffled(names, random.Random(20240611))
        fleet.wait_until("the simulator's clock", lambda: fleet.sim_time_s >= 1.0, 45)
        health = {name: fleet.healthcheck(name) for name in ("sim", "uav1")}
        code = fleet.wait_sim(90)
    finally:
        codes = fleet.stop()
    assert code == 0, fleet.tails()
    assert health == {"sim": 0, "uav1": 0}
    assert fleet.gcs_datagrams > 0  # the ground-station output goes where GCS says
    summary, written = _score(fleet)
    _assert_tracks(summary)
    assert written["joined"] == summary["joined"]
    assert [u["rmse_estimate_m"] for u in written["uavs"]] == pytest.approx(
        [u["rmse_estimate_m"] for u in summary["uavs"]])
    # the companions stop on SIGTERM and leave their stats where --stats says
    assert all(codes[n] == 0 for n in UAVS), codes
    for i in range(1, N + 1):
        assert (fleet.runs / "latest" / f"uav{i}-stats.json").is_file(), fleet.tails()


@needs_yaml
@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(240)
@pytest.mark.skipif(not Path("/proc/net/udp").exists(), reason="needs Linux /proc/net/udp")
def test_compose_late_companion_joins_late(tmp_path: Path, mqtt_url: str | None,
                                           pycache: Path) -> None:
    late = "uav6"
    fleet = NativeFleet(tmp_path, {"DURATION": "30", "SPEED": "10", "WAIT_FOLLOWERS": "3"},
                        mqtt_url, pycache)
    early = [n for n in UAVS if n != late]
    try:
        fleet.start_shuffled(early, random.Random(7))
        fleet.wait_until("the companions' sockets", lambda: fleet.companion_ports_bound(early), 45)
        fleet.start("sim")
        # the simulator starts without uav6 once WAIT_FOLLOWERS is over
        fleet.wait_until("the simulator's clock", lambda: fleet.sim_time_s >= 2.0, 45)
        fleet.start(late)
        code = fleet.wait_sim(90)
    finally:
        fleet.stop()
    assert code == 0, fleet.tails()
    # the entry point's score (the oracle comparison is the test above)
    summary = json.loads((fleet.runs / "latest" / "score.json").read_text())
    _assert_tracks(summary)
    joined = {int(k): v for k, v in summary["joined"].items()}
    assert joined[6] >= 2.0, joined
    assert all(joined[int(n[3:])] < 1.0 for n in early), joined
    published = {u["id"]: u["estimates_published"] for u in summary["uavs"]}
    assert published[6] < min(published[int(n[3:])] for n in early), published
