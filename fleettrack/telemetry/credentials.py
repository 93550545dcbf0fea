"""MQTT credentials: from a file or the environment, never from the command line.

A password in a process's arguments shows in ``ps`` and ``/proc/PID/cmdline`` to
every user of the machine, and a fleet is ten processes. So a broker URL carrying a
password is refused (`mqtt.parse_broker_url`) and the credentials come from:

1. ``--mqtt-credentials FILE``: one line ``user:password``, a file only its owner may
   read (mode 0600, as `fleettrack keygen` writes a signing key); a file that its
   group or others may read is refused, with the ``chmod`` to run;
2. else ``FLEETTRACK_MQTT_CREDENTIALS=FILE`` in the environment, the same file;
3. else ``FLEETTRACK_MQTT_USERNAME`` and ``FLEETTRACK_MQTT_PASSWORD`` (a process's
   environment is readable by its owner only).

`fleettrack up` hands its children the file's path (in their arguments: the path,
never the password) or their inherited environment. Stdlib only, no I/O beyond the
one file read or written.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

CREDENTIALS_ENV = "FLEETTRACK_MQTT_CREDENTIALS"
USERNAME_ENV = "FLEETTRACK_MQTT_USERNAME"
PASSWORD_ENV = "FLEETTRACK_MQTT_PASSWORD"

MAX_FILE_BYTES = 4096


@dataclass(frozen=True, slots=True)
class MqttCredentials:
    """A broker username and password; the password never shows in its repr."""

    username: str
    password: str = field(repr=False)

    def __post_init__(self) -> None:
        if not self.username or ":" in self.username or any(c in self.username for c in "\r\n"):
            raise ValueError("MQTT username must be non-empty, without ':' or a line break")
        if not self.password or any(c in self.password for c in "\r\n"):
            raise ValueError("MQTT password must be non-empty, without a line break")


def new_credentials(username: str) -> MqttCredentials:
    """Credentials with a fresh random password (256 bits from the OS)."""
    return MqttCredentials(username, secrets.token_urlsafe(32))


def read_credentials_file(path: str | os.PathLike[str],
                          what: str = "--mqtt-credentials") -> MqttCredentials:
    """The ``user:password`` of `path`; ValueError (one line, what to do) if it is not a
    regular file of at most 4 KiB readable by its owner only, or holds no such line."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise ValueError(f"{what} {p}: cannot read: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{what} {p}: not a regular file; pass a file holding user:password")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise ValueError(f"{what} {p}: mode {mode:04o} lets other users read the password; "
                         f"run chmod 600 {p}")
    if st.st_size > MAX_FILE_BYTES:
        raise ValueError(f"{what} {p}: {st.st_size} bytes; expected one line user:password")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise ValueError(f"{what} {p}: cannot read: {why}") from None
    lines = [line.strip() for line in text.splitlines()
             if line.strip() and not line.lstrip().startswith("#")]
    if len(lines) != 1 or ":" not in lines[0]:
        raise ValueError(f"{what} {p}: expected one line user:password")
    username, password = lines[0].split(":", 1)
    try:
        return MqttCredentials(username, password)
    except ValueError as exc:
        raise ValueError(f"{what} {p}: {exc}") from None


def write_credentials_file(path: str | os.PathLike[str], credentials: MqttCredentials) -> Path:
    """Create `path` (mode 0600, never overwriting) holding ``user:password``."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, f"{credentials.username}:{credentials.password}\n".encode())
    finally:
        os.close(fd)
    return p


def resolve_credentials(path: str | os.PathLike[str] | None,
                        environ: Mapping[str, str]) -> MqttCredentials | None:
    """The credentials a process uses: `path` (``--mqtt-credentials``), else the file
    named by ``FLEETTRACK_MQTT_CREDENTIALS``, else ``FLEETTRACK_MQTT_USERNAME`` and
    ``FLEETTRACK_MQTT_PASSWORD``, else None (anonymous). ValueError, one line, for a
    bad file or a username without a password (or the reverse)."""
    if path is not None:
        return read_credentials_file(path)
    env_file = environ.get(CREDENTIALS_ENV)
    if env_file:
        return read_credentials_file(env_file, what=CREDENTIALS_ENV)
    username, password = environ.get(USERNAME_ENV), environ.get(PASSWORD_ENV)
    if not username and not password:
        return None
    if not username or not password:
        given, missing = ((USERNAME_ENV, PASSWORD_ENV) if username else
                          (PASSWORD_ENV, USERNAME_ENV))
        raise ValueError(f"{given} is set but {missing} is not; set both, or neither")
    try:
        return MqttCredentials(username, password)
    except ValueError as exc:
        raise ValueError(f"{USERNAME_ENV}/{PASSWORD_ENV}: {exc}") from None


def mqtt_credentials_of(url: str | None, path: str | None,
                        environ: Mapping[str, str] | None = None,
                        ca_file: str | None = None) -> MqttCredentials | None:
    """A process shell's MQTT settings checked at its entry point: the URL (no password in
    it), the certificate `ca_file` to trust (``--mqtt-ca``: an mqtts:// URL and a PEM
    file) and the credentials `resolve_credentials` finds; None without a broker.
    ValueError, one line, for any of them."""
    if url is None:
        return None
    from fleettrack.telemetry.mqtt import parse_broker_url, tls_options_of

    parse_broker_url(url)
    tls_options_of(url, ca_file)
    return resolve_credentials(path, os.environ if environ is None else environ)
