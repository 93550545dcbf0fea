"""MQTT brokers on loopback for the fleet launcher, tests and benchmarks.

- `start_embedded_broker()` runs amqtt (pure Python, a project dependency) in
  a child process (default; ``python -m fleettrack.telemetry.broker``) or in a
  thread of this process, and returns once a real MQTT CONNECT succeeds. With a
  `BrokerAccess` (`create_broker_access`: what `fleettrack up` starts) it takes only
  the fleet's two users, each with a per-run random password in a 0600 file: ``fleet``
  may publish and subscribe under ``fleettrack/<fleet>/``, ``viewer`` may only
  subscribe there; anonymous clients and wrong passwords are refused at CONNECT
  (`broker_acl`). The child is handed the files' directory, never a password.
- `MosquittoProcess` runs the system's mosquitto with a generated config
  (loopback listener, anonymous, no persistence) on a free port, with
  stop/kill/restart on the same port; with a `BrokerAccess`, the same users and ACL
  as the embedded broker (mosquitto's password_file, hashed by mosquitto_passwd, and
  acl_file).

Readiness is always checked by connecting (CONNECT → CONNACK over a plain
socket, stdlib only), never by sleeping. This module does not import aiomqtt.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleettrack.telemetry.credentials import (
    MqttCredentials,
    new_credentials,
    read_credentials_file,
    write_credentials_file,
)

log = logging.getLogger(__name__)


class BrokerStartError(RuntimeError):
    """The broker did not come up (the message says why, with its log tail)."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on `host` (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def _mqtt_string(text: str) -> bytes:
    data = text.encode()
    return len(data).to_bytes(2, "big") + data


def _connect_packet(client_id: str, credentials: MqttCredentials | None = None) -> bytes:
    # MQTT 3.1.1 CONNECT: protocol name, level 4, clean session (+ user, password), 10 s.
    flags = 0x02 | (0xC0 if credentials is not None else 0)
    body = b"\x00\x04MQTT\x04" + bytes([flags]) + b"\x00\x0a" + _mqtt_string(client_id)
    if credentials is not None:
        body += _mqtt_string(credentials.username) + _mqtt_string(credentials.password)
    length, n = b"", len(body)
    while True:  # the remaining length, 7 bits a byte
        n, digit = divmod(n, 128)
        length += bytes([digit | (0x80 if n else 0)])
        if not n:
            return b"\x10" + length + body


def mqtt_ping(host: str, port: int, timeout_s: float = 1.0, tls: bool = False,
              credentials: MqttCredentials | None = None) -> bool:
    """One MQTT CONNECT/CONNACK round trip; True if the broker accepted it."""
    return mqtt_connack(host, port, timeout_s, tls, credentials) == 0


def mqtt_connack(host: str, port: int, timeout_s: float = 1.0, tls: bool = False,
                 credentials: MqttCredentials | None = None) -> int | None:
    """One MQTT CONNECT/CONNACK round trip: the CONNACK's return code (0 accepted, 4 bad
    user name or password, 5 not authorized), None without an answer."""
    try:
        with contextlib.ExitStack() as stack:
            raw = stack.enter_context(socket.create_connection((host, port), timeout=timeout_s))
            sock: socket.socket = raw
            if tls:
                import ssl

                ctx = ssl.create_default_context()
                ctx.check_hostname = False
                ctx.verify_mode = ssl.CERT_NONE
                sock = stack.enter_context(ctx.wrap_socket(raw, server_hostname=host))
            sock.settimeout(timeout_s)
            sock.sendall(_connect_packet(f"ping-{os.getpid()}-{time.monotonic_ns() % 10**9}",
                                         credentials))
            ack = b""
            while len(ack) < 4:
                chunk = sock.recv(4 - len(ack))
                if not chunk:
                    return None
                ack += chunk
            if ack[0] != 0x20:
                return None
            with contextlib.suppress(OSError):
                sock.sendall(b"\xe0\x00")  # DISCONNECT: no last will
            return ack[3]
    except OSError:
        return None


def wait_ready(host: str, port: int, timeout_s: float, *, tls: bool = False,
               alive: Callable[[], bool] = lambda: True,
               credentials: MqttCredentials | None = None) -> bool:
    """Poll `mqtt_ping` until it succeeds, `alive()` turns false, or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    delay = 0.01
    while time.monotonic() < deadline:
        if not alive():
            return False
        if mqtt_ping(host, port, timeout_s=min(1.0, timeout_s), tls=tls, credentials=credentials):
            return True
        time.sleep(delay)
        delay = min(delay * 2, 0.2)
    return False


def child_env() -> dict[str, str]:
    """Environment for a child ``python -m fleettrack...``: finds this checkout even
    when the package is not installed."""
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if root not in parts:
        env["PYTHONPATH"] = os.pathsep.join([root, *parts])
    return env


def _tail(path: Path, n: int = 2000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


# --------------------------------------------------------------------------- amqtt


@dataclass
class EmbeddedBroker:
    """A running amqtt broker; `stop()` is idempotent."""

    host: str
    port: int
    _stop: Callable[[], None] = field(repr=False)
    _stopped: bool = field(default=False, repr=False)
    tls: bool = False

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    def stop(self) -> None:
        if not self._stopped:
            self._stopped = True
            self._stop()

    def __enter__(self) -> EmbeddedBroker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


FLEET_USER = "fleet"
VIEWER_USER = "viewer"


@dataclass(frozen=True)
class BrokerAccess:
    """The embedded broker's users, their password files and the ACL of one fleet.

    Everything lives in `directory` (mode 0700): ``fleet.cred`` and ``viewer.cred``
    (``user:password``, 0600, for ``--mqtt-credentials``) and ``passwd`` (amqtt's
    ``user:argon2-hash`` lines). ``fleet`` may publish and subscribe anywhere under
    the fleet's prefix; ``viewer`` may subscribe there and publish nothing, so neither
    a command nor a (retained) status; anyone else may not connect."""

    directory: Path
    fleet: str = "default"

    @property
    def fleet_credentials_file(self) -> Path:
        return self.directory / "fleet.cred"

    @property
    def viewer_credentials_file(self) -> Path:
        return self.directory / "viewer.cred"

    @property
    def password_file(self) -> Path:
        return self.directory / "passwd"

    @property
    def fleet_credentials(self) -> MqttCredentials:
        return read_credentials_file(self.fleet_credentials_file)

    @property
    def viewer_credentials(self) -> MqttCredentials:
        return read_credentials_file(self.viewer_credentials_file)

    def publish_acl(self) -> dict[str, list[str]]:
        from fleettrack.telemetry.topics import Topics

        return {FLEET_USER: [f"{Topics(self.fleet).base}/#"], VIEWER_USER: []}

    def subscribe_acl(self) -> dict[str, list[str]]:
        from fleettrack.telemetry.topics import Topics

        mine = [f"{Topics(self.fleet).base}/#"]
        return {FLEET_USER: mine, VIEWER_USER: mine}


def create_broker_access(directory: Path, fleet: str = "default") -> BrokerAccess:
    """Fresh random passwords for the fleet's two users, written under `directory`
    (replacing those of an earlier run there)."""
    from pwdlib.hashers.argon2 import Argon2Hasher

    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    directory.chmod(0o700)
    access = BrokerAccess(directory, fleet)
    # The passwords are 256 random bits, not words a person chose: a slow hash buys
    # nothing, and amqtt checks it on every connect of ten processes sharing two cores.
    hasher = Argon2Hasher(time_cost=1, memory_cost=1024, parallelism=1)  # ~2 ms a check
    lines = []
    for user, path in ((FLEET_USER, access.fleet_credentials_file),
                       (VIEWER_USER, access.viewer_credentials_file)):
        path.unlink(missing_ok=True)
        credentials = new_credentials(user)
        write_credentials_file(path, credentials)
        lines.append(f"{user}:{hasher.hash(credentials.password)}\n")
    access.password_file.unlink(missing_ok=True)
    fd = os.open(access.password_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as out:
        out.writelines(lines)
    return access


def check_tls_pair(cert: str, key: str) -> None:
    """ValueError (one line) unless `cert` and `key` are a PEM certificate and its key."""
    import ssl

    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ValueError(f"--mqtt-tls-cert {cert} --mqtt-tls-key {key}: not a PEM certificate "
                         f"and its private key ({why})") from None


def amqtt_config(host: str, port: int, access: BrokerAccess | None = None,
                 tls: tuple[str, str] | None = None) -> dict[str, Any]:
    """amqtt's configuration: anonymous, or the users and ACL of `access`; a TLS listener
    with `tls` (certificate and key files, PEM)."""
    listener: dict[str, Any] = {"type": "tcp", "bind": f"{host}:{port}"}
    if tls is not None:
        listener.update(ssl=True, certfile=tls[0], keyfile=tls[1])
    if access is None:
        return {"listeners": {"default": listener},
                "plugins": {"amqtt.plugins.authentication.AnonymousAuthPlugin":
                            {"allow_anonymous": True}}}
    publish = access.publish_acl()
    return {
        "listeners": {"default": listener},
        "plugins": {
            "fleettrack.telemetry.broker_acl.FleetAuthPlugin":
                {"password_file": str(access.password_file), "publish_acl": publish},
            "fleettrack.telemetry.broker_acl.FleetTopicPlugin":
                {"publish_acl": publish, "subscribe_acl": access.subscribe_acl()},
        },
    }


def start_embedded_broker(host: str = "127.0.0.1", port: int = 0, *, in_process: bool = False,
                          timeout_s: float = 10.0, access: BrokerAccess | None = None,
                          tls: tuple[str, str] | None = None) -> EmbeddedBroker:
    """Start amqtt on `host:port` (0 = a free port) and return once it answers CONNECT
    (with the fleet user's credentials when `access` is given; over TLS with `tls`, the
    listener's certificate and key files)."""
    ready_as = access.fleet_credentials if access is not None else None
    if tls is not None:
        check_tls_pair(*tls)
    if in_process:
        return _start_in_thread(host, port or free_port(host), timeout_s, access, ready_as, tls)
    attempts = 3 if port == 0 else 1
    last = ""
    for _ in range(attempts):
        chosen = port or free_port(host)
        logfile = Path(tempfile.mkstemp(prefix="amqtt-", suffix=".log")[1])
        with logfile.open("wb") as out:
            proc = subprocess.Popen(
                [sys.executable, "-m", "fleettrack.telemetry.broker",
                 "--host", host, "--port", str(chosen),
                 *(["--access", str(access.directory), "--fleet", access.fleet]
                   if access is not None else []),
                 *(["--tls-cert", tls[0], "--tls-key", tls[1]] if tls is not None else [])],
                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=child_env(),
            )
        if wait_ready(host, chosen, timeout_s, alive=functools.partial(_alive, proc),
                      credentials=ready_as, tls=tls is not None):
            return EmbeddedBroker(host, chosen, functools.partial(_stop_process, proc, logfile),
                                  tls=tls is not None)
        _stop_process(proc, None)
        last = _tail(logfile)
        logfile.unlink(missing_ok=True)
    raise BrokerStartError(f"amqtt did not start on {host}:{port or '<free port>'}: {last}")


def _alive(proc: subprocess.Popen[bytes]) -> bool:
    return proc.poll() is None


def _stop_process(proc: subprocess.Popen[bytes], logfile: Path | None,
                  timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    if logfile is not None:
        logfile.unlink(missing_ok=True)


def _start_in_thread(host: str, port: int, timeout_s: float, access: BrokerAccess | None,
                     ready_as: MqttCredentials | None,
                     tls: tuple[str, str] | None) -> EmbeddedBroker:
    from amqtt.broker import Broker

    loop = asyncio.new_event_loop()
    started = threading.Event()
    failure: list[BaseException] = []
    holder: dict[str, Broker] = {}

    async def _start() -> None:
        broker = Broker(amqtt_config(host, port, access, tls), loop=loop)
        await broker.start()
        holder["broker"] = broker

    def _main() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(_start())
        except BaseException as exc:  # reported to the starting thread
            failure.append(exc)
            started.set()
            return
        started.set()
        loop.run_forever()
        loop.close()

    thread = threading.Thread(target=_main, name=f"amqtt-{port}", daemon=True)
    thread.start()
    if not started.wait(timeout_s) or failure or not wait_ready(
            host, port, timeout_s, credentials=ready_as, tls=tls is not None):
        raise BrokerStartError(f"amqtt did not start on {host}:{port}: {failure[:1]}")

    def _stop() -> None:
        fut = asyncio.run_coroutine_threadsafe(holder["broker"].shutdown(), loop)
        with contextlib.suppress(Exception):
            fut.result(timeout_s)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout_s)

    return EmbeddedBroker(host, port, _stop, tls=tls is not None)


async def _serve(host: str, port: int, access: BrokerAccess | None,
                 tls: tuple[str, str] | None) -> None:
    from amqtt.broker import Broker

    broker = Broker(amqtt_config(host, port, access, tls))
    await broker.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    async with asyncio.timeout(5):
        await broker.shutdown()


# --------------------------------------------------------------------------- mosquitto


def find_mosquitto() -> str | None:
    """Path of the mosquitto binary (PATH, then /usr/sbin), or None."""
    found = shutil.which("mosquitto")
    if found:
        return found
    for candidate in ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto"):
        if os.access(candidate, os.X_OK):
            return candidate
    return None


class MosquittoProcess:
    """mosquitto on a loopback port with a generated config.

    ``with MosquittoProcess() as m: ... m.url ...``; `stop()`, `kill()` (SIGKILL)
    and `start()` again reuse the same port, so clients see a broker restart.
    Pass `tls_cert`/`tls_key` (PEM) to make the listener TLS (then `url` is mqtts://),
    and `access` to take only its users, with its ACL (no anonymous client).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, binary: str | None = None,
                 tls_cert: str | None = None, tls_key: str | None = None,
                 extra_config: str = "", access: BrokerAccess | None = None) -> None:
        found = binary or find_mosquitto()
        if found is None:
            raise BrokerStartError("mosquitto binary not found (apt-get install mosquitto)")
        self.binary = found
        self.host = host
        self.port = port or free_port(host)
        self.tls = tls_cert is not None
        self._dir = Path(tempfile.mkdtemp(prefix="mosquitto-"))
        self.config_path = self._dir / "mosquitto.conf"
        self.log_path = self._dir / "mosquitto.log"
        self.access = access
        lines = [
            f"listener {self.port} {host}",
            "allow_anonymous true" if access is None else "allow_anonymous false",
            "persistence false",
            "log_dest stderr",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "max_queued_messages 10000",
            "set_tcp_nodelay true",
        ]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            lines.append("user root")  # do not drop to 'mosquitto': it could not read our files
        if tls_cert is not None:
            if tls_key is None:
                raise ValueError("tls_cert needs tls_key")
            lines += [f"certfile {tls_cert}", f"keyfile {tls_key}"]
        if access is not None:
            lines += self._access_files(access)
        self.config_path.write_text("\n".join(lines) + "\n" + extra_config)
        self._proc: subprocess.Popen[bytes] | None = None

    def _access_files(self, access: BrokerAccess) -> list[str]:
        """mosquitto's password file (hashed in place by mosquitto_passwd -U: no password
        on its command line) and ACL file for `access`; their config lines."""
        passwd = self._dir / "passwd"
        fd = os.open(passwd, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as out:
            for creds in (access.fleet_credentials, access.viewer_credentials):
                out.write(f"{creds.username}:{creds.password}\n")
        tool = shutil.which("mosquitto_passwd") or str(Path(self.binary).with_name(
            "mosquitto_passwd"))
        done = subprocess.run([tool, "-U", str(passwd)], capture_output=True, text=True,
                              timeout=30, check=False)
        if done.returncode != 0:
            raise BrokerStartError(f"mosquitto_passwd -U failed: {done.stderr.strip()}")
        acl = self._dir / "acl"
        rules = []
        for user in (FLEET_USER, VIEWER_USER):
            rules.append(f"user {user}")
            writes = access.publish_acl()[user]
            for pattern in access.subscribe_acl()[user]:
                rules.append(f"topic {'readwrite' if pattern in writes else 'read'} {pattern}")
        acl.write_text("\n".join(rules) + "\n")
        acl.chmod(0o600)
        return [f"password_file {passwd}", f"acl_file {acl}"]

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self, timeout_s: float = 10.0) -> MosquittoProcess:
        if self.running:
            return self
        with self.log_path.open("ab") as out:
            self._proc = subprocess.Popen(
                [self.binary, "-c", str(self.config_path)],
                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
            )
        proc = self._proc
        ready_as = self.access.fleet_credentials if self.access is not None else None
        if not wait_ready(self.host, self.port, timeout_s, tls=self.tls,
                          alive=lambda: proc.poll() is None, credentials=ready_as):
            self.stop()
            raise BrokerStartError(
                f"mosquitto did not start on {self.host}:{self.port}: {_tail(self.log_path)}"
            )
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM, wait (bounded), SIGKILL if it lingers."""
        if self._proc is not None:
            _stop_process(self._proc, None, timeout_s)
            self._proc = None

    def kill(self) -> None:
        """SIGKILL: a broker crash, no goodbye to the clients."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)
        self._proc = None

    def restart(self, timeout_s: float = 10.0) -> MosquittoProcess:
        self.stop()
        return self.start(timeout_s)

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> MosquittoProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m fleettrack.telemetry.broker [--host H] [--port N] [--access DIR --fleet F]``:
    run amqtt until SIGTERM (with `access`: the users and ACL of `BrokerAccess(DIR, F)`)."""
    parser = argparse.ArgumentParser(description="embedded amqtt broker for fleettrack")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=1883)
    parser.add_argument("--access", default=None, metavar="DIR",
                        help="directory of create_broker_access (passwd, the fleet's users)")
    parser.add_argument("--fleet", default="default")
    parser.add_argument("--tls-cert", default=None, metavar="PEM")
    parser.add_argument("--tls-key", default=None, metavar="PEM")
    args = parser.parse_args(argv)
    tls = (args.tls_cert, args.tls_key) if args.tls_cert else None
    access = BrokerAccess(Path(args.access), args.fleet) if args.access else None
    from fleettrack.runtime import die_with_parent

    die_with_parent()  # started by `fleettrack up`: not to outlive it
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    asyncio.run(_serve(args.host, args.port, access, tls))
    return 0


if __name__ == "__main__":
    sys.exit(main())
