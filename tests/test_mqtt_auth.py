"""MQTT credentials and the embedded broker's users and ACL, against the real brokers.

- Credentials come from a 0600 file or the environment; a URL with a password in it,
  and a credentials file other users may read, are one-line errors before anything
  starts.
- The embedded broker (amqtt, in its own process, as `fleettrack up` runs it) refuses
  anonymous clients and wrong passwords; the fleet's user publishes commands; the
  read-only viewer can neither publish a command nor leave a spoofed retained
  "simulator offline" status, not even as its last will.
- `fleettrack up` hands the password to none of its ten processes' command lines, and
  the fleet it flies is seen over MQTT with the run's credentials.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from fleettrack.telemetry.broker import (
    BrokerAccess,
    MosquittoProcess,
    create_broker_access,
    find_mosquitto,
    mqtt_connack,
    start_embedded_broker,
)
from fleettrack.telemetry.credentials import (
    CREDENTIALS_ENV,
    PASSWORD_ENV,
    USERNAME_ENV,
    MqttCredentials,
    read_credentials_file,
    resolve_credentials,
    write_credentials_file,
)
from fleettrack.telemetry.mqtt import Received, TelemetryClient, parse_broker_url
from fleettrack.telemetry.topics import FaultCommand, Topics, decode_message, status_payload

REPO = Path(__file__).resolve().parents[1]
T = Topics("default")
FAST = {"backoff_initial_s": 0.05, "backoff_max_s": 0.3, "timeout_s": 3.0}
REFUSED = (4, 5)  # CONNACK: bad user name or password, not authorized


# --------------------------------------------------------------------------- credentials


def test_credentials_file_only_its_owner_reads(tmp_path: Path) -> None:
    path = write_credentials_file(tmp_path / "c", MqttCredentials("ops", "pa:ss word"))
    assert path.stat().st_mode & 0o777 == 0o600
    got = read_credentials_file(path)
    assert (got.username, got.password) == ("ops", "pa:ss word")  # first ':' splits
    assert "pa:ss" not in repr(got)
    path.chmod(0o644)
    with pytest.raises(ValueError, match="chmod 600") as refused:
        read_credentials_file(path)
    assert "\n" not in str(refused.value) and "pa:ss" not in str(refused.value)
    for text, why in (("ops\n", "user:password"), ("a:b\nc:d\n", "one line"),
                      (":pw\n", "username")):
        bad = tmp_path / f"bad{len(text)}"
        bad.write_text(text)
        bad.chmod(0o600)
        with pytest.raises(ValueError, match=why):
            read_credentials_file(bad)
    with pytest.raises(ValueError, match="cannot read"):
        read_credentials_file(tmp_path / "missing")


def test_credentials_from_the_environment(tmp_path: Path) -> None:
    assert resolve_credentials(None, {}) is None
    env = {USERNAME_ENV: "ops", PASSWORD_ENV: "s3cret"}
    got = resolve_credentials(None, env)
    assert got is not None and (got.username, got.password) == ("ops", "s3cret")
    with pytest.raises(ValueError, match=f"{PASSWORD_ENV} is not"):
        resolve_credentials(None, {USERNAME_ENV: "ops"})
    path = write_credentials_file(tmp_path / "c", MqttCredentials("file-user", "f"))
    by_env_file = resolve_credentials(None, {**env, CREDENTIALS_ENV: str(path)})
    assert by_env_file is not None and by_env_file.username == "file-user"
    explicit = resolve_credentials(path, env)  # --mqtt-credentials wins over everything
    assert explicit is not None and explicit.username == "file-user"


@pytest.mark.io
def test_a_password_in_the_url_is_refused_before_anything_starts(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--mqtt-credentials") as refused:
        parse_broker_url("mqtt://ops:hunter2@127.0.0.1:1883")
    assert "hunter2" not in str(refused.value)
    assert parse_broker_url("mqtt://ops@127.0.0.1:1883").username == "ops"
    # the process shells and `up` say so in one line, exit 2, without echoing it
    for argv in (["-m", "companion", "--id", "1", "--scenario", "scenarios/paper.toml",
                  "--mqtt", "mqtt://ops:hunter2@127.0.0.1:1"],
                 ["-m", "fleettrack", "up", "scenarios/paper.toml", "--gcs", "none",
                  "--out", str(tmp_path / "run"), "--mqtt", "mqtt://ops:hunter2@127.0.0.1:1"]):
        done = subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True,
                              text=True, timeout=60)
        assert done.returncode == 2, done.stderr
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert "--mqtt-credentials" in lines[-1] and "hunter2" not in done.stderr
    readable = write_credentials_file(tmp_path / "c", MqttCredentials("ops", "hunter2"))
    readable.chmod(0o640)
    done = subprocess.run(
        [sys.executable, "-m", "fleettrack", "up", "scenarios/paper.toml", "--gcs", "none",
         "--out", str(tmp_path / "run"), "--mqtt", "mqtt://127.0.0.1:1",
         "--mqtt-credentials", str(readable)], cwd=REPO, capture_output=True, text=True,
        timeout=60)
    assert done.returncode == 2 and "chmod 600" in done.stderr.splitlines()[-1], done.stderr
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- embedded broker


@pytest.fixture(scope="module", params=["amqtt", "mosquitto", "compose"])
def secured(request: pytest.FixtureRequest,
            tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, BrokerAccess]]:
    """The embedded broker as `fleettrack up` starts it (its own process, the run's users),
    mosquitto with the same users and ACL (an external broker set up alike), and the
    compose fleet's broker (docker/broker-start.sh, run natively on loopback)."""
    access = create_broker_access(tmp_path_factory.mktemp("run") / "mqtt", "default")
    if request.param in ("mosquitto", "compose") and find_mosquitto() is None:
        if os.environ.get("CI"):
            pytest.fail("mosquitto binary missing but CI is set (apt-get install mosquitto)")
        pytest.skip("mosquitto binary not installed")
    if request.param == "mosquitto":
        with MosquittoProcess(access=access) as m:
            yield m.url, access
        return
    if request.param == "compose":
        yield from _compose_broker(access)
        return
    broker = start_embedded_broker(access=access)
    try:
        yield broker.url, access
    finally:
        broker.stop()


def _compose_broker(access: BrokerAccess) -> Iterator[tuple[str, BrokerAccess]]:
    """docker/broker-start.sh as the compose file starts it, with the passwords of
    `access` in its environment (as the env file gives them), on a free loopback port."""
    import shutil
    import tempfile

    from fleettrack.telemetry.broker import free_port, wait_ready
    from tools.compose import VIEWER_PASSWORD_ENV

    port = free_port()
    files = Path(tempfile.mkdtemp(prefix="compose-broker-"))  # its own: made private
    fleet, viewer = access.fleet_credentials, access.viewer_credentials
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "FLEET": access.fleet,
           USERNAME_ENV: fleet.username, PASSWORD_ENV: fleet.password,
           VIEWER_PASSWORD_ENV: viewer.password, "FLEETTRACK_MQTT_DIR": str(files),
           "MQTT_LISTEN_PORT": str(port), "MQTT_LISTEN_HOST": "127.0.0.1"}
    binary = find_mosquitto()
    assert binary is not None
    env["PATH"] = f"{Path(binary).parent}:{env['PATH']}"
    log = files.parent / f"{files.name}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(["sh", str(REPO / "docker" / "broker-start.sh")], env=env,
                                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
    try:
        assert wait_ready("127.0.0.1", port, 10.0, alive=lambda: proc.poll() is None,
                          credentials=fleet), log.read_text()
        # the passwords are hashed for the broker, and in none of its arguments
        assert fleet.password not in (files / "passwd").read_text()
        assert viewer.password.encode() not in Path(f"/proc/{proc.pid}/cmdline").read_bytes()
        yield f"mqtt://127.0.0.1:{port}", access
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(files, ignore_errors=True)
        log.unlink(missing_ok=True)


async def wait_until(pred: Callable[[], bool], timeout_s: float = 5.0, what: str = "") -> None:
    try:
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.01)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}") from None


@pytest.mark.io
def test_access_files_are_private(secured: tuple[str, BrokerAccess]) -> None:
    _, access = secured
    assert access.directory.stat().st_mode & 0o777 == 0o700
    for path in (access.fleet_credentials_file, access.viewer_credentials_file,
                 access.password_file):
        assert path.stat().st_mode & 0o777 == 0o600, path
    fleet, viewer = access.fleet_credentials, access.viewer_credentials
    assert fleet.password != viewer.password and len(fleet.password) >= 40
    assert fleet.password not in access.password_file.read_text()  # only its hash


@pytest.mark.io
def test_anonymous_and_wrong_passwords_are_refused(secured: tuple[str, BrokerAccess]) -> None:
    url, access = secured
    u = parse_broker_url(url)
    fleet = access.fleet_credentials
    assert mqtt_connack(u.host, u.port) in REFUSED
    assert mqtt_connack(u.host, u.port,
                        credentials=MqttCredentials(fleet.username, "x" + fleet.password)) \
        in REFUSED
    assert mqtt_connack(u.host, u.port,
                        credentials=MqttCredentials("intruder", fleet.password)) in REFUSED
    assert mqtt_connack(u.host, u.port, credentials=fleet) == 0
    assert mqtt_connack(u.host, u.port, credentials=access.viewer_credentials) == 0

    async def main() -> None:  # the project's client: refused, over and over, never connected
        client = TelemetryClient(url, "anonymous-probe", **FAST)
        runner = asyncio.create_task(client.run())
        try:
            await wait_until(lambda: client.stats.connect_failures >= 2, what="two refusals")
            assert client.stats.connects == 0
        finally:
            runner.cancel()
            with pytest.raises(asyncio.CancelledError):
                await runner

    asyncio.run(main())


@pytest.mark.io
def test_only_the_fleet_publishes_commands_and_statuses(
        secured: tuple[str, BrokerAccess]) -> None:
    """The issue's attack: a spoofed retained "simulator offline" and a fault command,
    from a client that may read the fleet's topics. Neither gets through; the same
    messages from the fleet's user do."""
    url, access = secured
    fleet, viewer = access.fleet_credentials, access.viewer_credentials
    spoof = status_payload(False, "default-sim", "will")
    command = FaultCommand(action="inject", kind="loc", uav=2, id="c0ffee").to_payload()

    async def main() -> None:
        got: list[Received] = []
        sim = TelemetryClient(url, "default-sim", status_topic=T.sim_status, credentials=fleet,
                              on_message=got.append, **FAST)
        sim.subscribe(T.everything, qos=1)
        attacker = TelemetryClient(url, "viewer-1", credentials=viewer, **FAST)
        attacker.subscribe(T.everything, qos=1)  # reading is allowed
        operator = TelemetryClient(url, "inject-1", credentials=fleet, **FAST)
        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(c.run()) for c in (sim, attacker, operator)]
            for c in (sim, attacker, operator):
                async with asyncio.timeout(5):
                    await c.wait_connected()
            await wait_until(lambda: any(m.topic == T.sim_status for m in got),
                             what="the simulator's own online status")
            attacker.publish(T.cmd_fault, command, qos=1)
            attacker.publish(T.sim_status, spoof, qos=1, retain=True)
            await wait_until(lambda: attacker.stats.sent == 2, what="the broker's PUBACKs")
            # the marker goes after the spoofs were acknowledged: once it is here, they
            # would be too, had the broker passed them on
            operator.publish(T.cmd_fault, {**command, "id": "marker"}, qos=1)
            await wait_until(lambda: any(b'"marker"' in m.payload for m in got),
                             what="the fleet user's command")
            seen = [(m.topic, json.loads(m.payload)) for m in got]
            assert not any(t == T.cmd_fault and p["id"] == "c0ffee" for t, p in seen), seen
            assert not any(t == T.sim_status and p["status"] == "offline" for t, p in seen)
            assert attacker.stats.received >= 1  # it saw the marker: it reads, only
            # a client connecting now gets the retained status: the simulator's own
            late: list[Received] = []
            viewer_late = TelemetryClient(url, "viewer-2", credentials=viewer,
                                          on_message=late.append, **FAST)
            viewer_late.subscribe(T.sim_status, qos=1)
            tasks.append(tg.create_task(viewer_late.run()))
            await wait_until(lambda: bool(late), what="the retained status")
            assert decode_message("status", late[-1].payload)["status"] == "online"
            for task in tasks:
                task.cancel()

    asyncio.run(main())


def _connect_with_will(client_id: str, creds: MqttCredentials, topic: str,
                       will: bytes) -> bytes:
    """An MQTT 3.1.1 CONNECT with a retained QoS 1 last will (flags: user, password,
    will retain, will QoS 1, will, clean session)."""
    def string(data: bytes) -> bytes:
        return len(data).to_bytes(2, "big") + data

    body = (b"\x00\x04MQTT\x04" + bytes([0x80 | 0x40 | 0x20 | 0x08 | 0x04 | 0x02])
            + b"\x00\x0a" + string(client_id.encode()) + string(topic.encode()) + string(will)
            + string(creds.username.encode()) + string(creds.password.encode()))
    assert len(body) < 128 * 128
    return b"\x10" + bytes([len(body) % 128 | 0x80, len(body) // 128]) + body


@pytest.mark.io
def test_a_last_will_outside_the_acl_never_lands(secured: tuple[str, BrokerAccess]) -> None:
    """A viewer whose last will is a retained "simulator offline" drops its connection.
    amqtt publishes a will without asking the topic ACL, so the embedded broker refuses
    such a CONNECT; mosquitto takes it and drops the will. Either way the retained
    status stays the simulator's own."""
    url, access = secured
    u = parse_broker_url(url)
    spoof = json.dumps(status_payload(False, "default-sim", "will")).encode()

    async def main() -> None:
        sim = TelemetryClient(url, "default-sim", status_topic=T.sim_status,
                              credentials=access.fleet_credentials, **FAST)
        async with asyncio.TaskGroup() as tg:
            runner = tg.create_task(sim.run())
            async with asyncio.timeout(5):
                await sim.wait_connected()
            reader, writer = await asyncio.open_connection(u.host, u.port)
            writer.write(_connect_with_will("viewer-will", access.viewer_credentials,
                                            T.sim_status, spoof))
            await writer.drain()
            async with asyncio.timeout(5):
                connack = await reader.read(4)
            writer.transport.abort()  # no DISCONNECT: the broker's cue for the will
            late: list[Received] = []
            probe = TelemetryClient(url, "probe", credentials=access.viewer_credentials,
                                    on_message=late.append, **FAST)
            # a marker from the fleet after the drop: the will, if sent, came before it
            probe.subscribe(T.everything, qos=1)
            prober = tg.create_task(probe.run())
            async with asyncio.timeout(5):
                await probe.wait_connected()
            await asyncio.sleep(0)  # let the broker see the dropped socket first
            sim.publish(T.cmd_fault, {"marker": True}, qos=1)
            await wait_until(lambda: any(m.topic == T.cmd_fault for m in late),
                             what="the fleet's marker")
            statuses = [json.loads(m.payload)["status"] for m in late
                        if m.topic == T.sim_status]
            assert statuses and set(statuses) == {"online"}, (connack, statuses)
            runner.cancel()
            prober.cancel()

    asyncio.run(main())


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    """A self-signed certificate naming 127.0.0.1, and its key (PEM files)."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed (needed to make a test certificate)")
    where = tmp_path_factory.mktemp("tls")
    cert, key = where / "cert.pem", where / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout",
                    str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1", "-addext",
                    "subjectAltName=IP:127.0.0.1", "-days", "1"],
                   check=True, capture_output=True, timeout=20)
    return str(cert), str(key)


# paho-mqtt 2.2 does not close its socket when the TLS handshake fails (as in
# tests/test_telemetry.py::test_mqtts_with_ca_file): collected here, with its warning.
@pytest.mark.io
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_the_embedded_broker_over_tls(certificate: tuple[str, str], tmp_path: Path) -> None:
    """The fleet's user over TLS, the certificate trusted; refused without the password,
    and a client that does not trust the certificate never connects."""
    from fleettrack.telemetry.mqtt import TlsOptions, tls_options_of

    access = create_broker_access(tmp_path / "mqtt", "default")
    with start_embedded_broker(access=access, tls=certificate) as broker:
        assert broker.url.startswith("mqtts://")
        assert mqtt_connack(broker.host, broker.port) is None  # no TLS: no answer
        assert mqtt_connack(broker.host, broker.port, tls=True) in REFUSED
        assert mqtt_connack(broker.host, broker.port, tls=True,
                            credentials=access.fleet_credentials) == 0
        trusted = tls_options_of(broker.url, certificate[0])
        assert isinstance(trusted, TlsOptions)

        async def main() -> None:
            got: list[Received] = []
            fleet = TelemetryClient(broker.url, "tls-fleet", tls=trusted, on_message=got.append,
                                    credentials=access.fleet_credentials, **FAST)
            fleet.subscribe(T.cmd_fault, qos=1)
            untrusted = TelemetryClient(broker.url, "tls-untrusted",
                                        credentials=access.fleet_credentials, **FAST)
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(c.run()) for c in (fleet, untrusted)]
                async with asyncio.timeout(5):
                    await fleet.wait_connected()
                fleet.publish(T.cmd_fault, {"over": "tls"}, qos=1)
                await wait_until(lambda: bool(got), what="the command over TLS")
                await wait_until(lambda: untrusted.stats.connect_failures >= 1,
                                 what="the untrusting client's failure")
                assert untrusted.stats.connects == 0
                assert "CERTIFICATE_VERIFY_FAILED" in untrusted.stats.last_error
                for task in tasks:
                    task.cancel()
            gc.collect()  # the leaked socket's warning lands here, under this test's filter

        asyncio.run(main())
    with pytest.raises(ValueError, match="not a PEM certificate"):
        start_embedded_broker(access=access, tls=(certificate[1], certificate[1]))
    with pytest.raises(ValueError, match="mqtts://"):
        tls_options_of("mqtt://127.0.0.1:1883", certificate[0])


# --------------------------------------------------------------------------- fleettrack up


def _cmdlines() -> dict[int, bytes]:
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                found[int(entry.name)] = (entry / "cmdline").read_bytes()
            except OSError:
                continue
    return found


def _small_scenario(tmp_path: Path) -> Path:
    """The nominal scenario with three followers: a light fleet for a test about the bus."""
    text = (REPO / "scenarios" / "nominal.toml").read_text().replace("uavs = 8", "uavs = 3")
    path = tmp_path / "three.toml"
    path.write_text(text.replace('name = "nominal"', 'name = "three"'))
    return path


@pytest.mark.slow
@pytest.mark.fleet
@pytest.mark.timeout(150)
@pytest.mark.parametrize("how", ["embedded", "embedded-tls", "file", "environment"])
def test_up_keeps_the_password_out_of_every_command_line(
        how: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """`up` with its embedded broker (plain or TLS), and with an external one (mosquitto
    with the same users) given `--mqtt-credentials FILE` or the environment: the fleet is
    on the bus with the credentials, and no command line on the machine holds a password."""
    from fleettrack.telemetry.mqtt import TlsOptions
    from tests.test_up_signals import fleet_pids

    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items()
           if k not in (CREDENTIALS_ENV, USERNAME_ENV, PASSWORD_ENV)}
    cmd = [sys.executable, "-m", "fleettrack", "up", str(_small_scenario(tmp_path)),
           "--duration", "60", "--speed", "5", "--out", str(out), "--gcs", "none",
           "--realtime", "off", "--quiet"]
    external = None
    tls = None
    if how.startswith("embedded"):
        access = BrokerAccess(out / "mqtt", "default")  # up writes it
        if how == "embedded-tls":
            cert, key = request.getfixturevalue("certificate")
            cmd += ["--mqtt-tls-cert", cert, "--mqtt-tls-key", key]
            tls = TlsOptions(ca_file=cert)
    else:
        if find_mosquitto() is None:
            pytest.skip("mosquitto binary not installed")
        access = create_broker_access(tmp_path / "users", "default")
        external = MosquittoProcess(access=access).start()
        cmd += ["--mqtt", external.url]
        if how == "file":
            cmd += ["--mqtt-credentials", str(access.fleet_credentials_file)]
        else:
            env[USERNAME_ENV] = access.fleet_credentials.username
            env[PASSWORD_ENV] = access.fleet_credentials.password
    processes = 3 + 1 + how.startswith("embedded")  # companions, the simulator, the broker
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env)
    try:
        deadline = time.monotonic() + 60
        while len(fleet_pids(proc.pid)) < processes or not (out / "run.tlog").exists():
            assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
            assert time.monotonic() < deadline, "the fleet did not come up"
            time.sleep(0.1)
        secrets_ = [access.fleet_credentials.password.encode(),
                    access.viewer_credentials.password.encode()]
        pids = fleet_pids(proc.pid) | {proc.pid}
        cmdlines = _cmdlines()
        assert pids <= set(cmdlines)
        leaks = [pid for pid, line in cmdlines.items() if any(s in line for s in secrets_)]
        assert leaks == [], [cmdlines[p] for p in leaks]
        handed = sum(b"--mqtt-credentials" in cmdlines[p] for p in pids - {proc.pid})
        assert handed == (0 if how == "environment" else 4)  # sim + 3 companions, by path
        url = external.url if external is not None else (
            f"{'mqtts' if tls else 'mqtt'}://{_broker_address(pids, cmdlines)}")

        async def watch() -> dict[int, int]:  # the fleet flies on the bus, seen read-only
            states: dict[int, int] = {}
            status: dict[str, str] = {}

            def on(m: Received) -> None:
                parts = m.topic.split("/")
                if parts[-1] == "state":
                    states[int(parts[3])] = states.get(int(parts[3]), 0) + 1
                elif m.topic == T.sim_status:
                    status["sim"] = json.loads(m.payload)["status"]

            client = TelemetryClient(url, "ground", credentials=access.viewer_credentials,
                                     tls=tls, on_message=on, **FAST)
            client.subscribe(T.everything, qos=0)
            runner = asyncio.create_task(client.run())
            try:
                await wait_until(lambda: len(states) == 3 and status.get("sim") == "online",
                                 timeout_s=20, what="every follower's state")
            finally:
                runner.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await runner
            return states

        assert sorted(asyncio.run(watch())) == [1, 2, 3]
    finally:
        proc.terminate()
        proc.communicate(timeout=60)
        if external is not None:
            external.close()


def _broker_address(pids: set[int], cmdlines: dict[int, bytes]) -> str:
    """host:port of the embedded broker, from its own command line."""
    for pid in pids:
        args = cmdlines[pid].split(b"\0")
        if b"fleettrack.telemetry.broker" in args:
            host = args[args.index(b"--host") + 1].decode()
            return f"{host}:{args[args.index(b'--port') + 1].decode()}"
    raise AssertionError("no embedded broker among the fleet's processes")
