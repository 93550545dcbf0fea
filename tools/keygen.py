"""`fleettrack keygen FILE`: write a new MAVLink 2 signing key for a fleet.

The key is 32 random bytes from the OS (`secrets.token_bytes`), written as 64 hex
characters and a newline, the form `--signing-key FILE` reads (fleettrack.runtime).
The file is created with mode 0600 and never overwritten unless `--force` is given.
Every process of a fleet (simulator, companions, replay) takes the same file.

With `--passphrase` the key is instead SHA-256 of a passphrase read from standard input
(never from the command line, where `ps` shows it), as MAVProxy's signing module derives
its key: then `signing key PASSPHRASE` in MAVProxy signs with the fleet's key
(docs/simulator.md, "A signed fleet's ground stations").
"""

from __future__ import annotations

import argparse
import hashlib
import os
import secrets
import sys
from pathlib import Path

KEY_BYTES = 32


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase, as MAVProxy's `signing` module computes it.

    The passphrase must be printable ASCII without spaces (MAVProxy takes it as one
    command word and encodes it as ASCII), 8 characters at least."""
    if not passphrase.isascii() or not passphrase.isprintable() or any(
            c.isspace() for c in passphrase):
        raise ValueError("the passphrase must be printable ASCII without spaces "
                         "(MAVProxy reads it as one word)")
    if len(passphrase) < 8:
        raise ValueError(f"the passphrase must have 8 characters at least, got "
                         f"{len(passphrase)}")
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def write_key(path: Path, *, force: bool = False, key: bytes | None = None) -> bytes:
    """Create `path` holding `key` (default: a fresh random one) as hex, readable by its
    owner only; return the key."""
    if key is None:
        key = secrets.token_bytes(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode("ascii") + b"\n")
    finally:
        os.close(fd)
    return key


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", type=Path, help="where to write the key")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file")
    parser.add_argument("--passphrase", action="store_true",
                        help="derive the key from a passphrase read from standard input "
                        "(SHA-256, as MAVProxy's 'signing key PASSPHRASE')")


def _read_passphrase() -> str:
    if sys.stdin.isatty():
        import getpass
        return getpass.getpass("passphrase: ")
    return sys.stdin.readline().rstrip("\r\n")


def run(args: argparse.Namespace) -> int:
    key = None
    if args.passphrase:
        try:
            key = passphrase_key(_read_passphrase())
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    try:
        write_key(args.file, force=args.force, key=key)
    except FileExistsError:
        print(f"error: {args.file} exists; pass --force to replace its key", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: cannot write {args.file}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"wrote a new signing key to {args.file} (mode 0600); pass it to every process "
          f"with --signing-key {args.file}")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="fleettrack keygen", description=__doc__.splitlines()[0])
    add_arguments(p)
    sys.exit(run(p.parse_args()))
