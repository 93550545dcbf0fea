"""`fleettrack keygen FILE`: write a new MAVLink 2 signing key for a fleet.

The key is 32 random bytes from the OS (`secrets.token_bytes`), written as 64 hex
characters and a newline, the form `--signing-key FILE` reads (fleettrack.runtime).
The file is created with mode 0600 and never overwritten unless `--force` is given.
Every process of a fleet (simulator, companions, replay) takes the same file.
"""

from __future__ import annotations

import argparse
import os
import secrets
import sys
from pathlib import Path

KEY_BYTES = 32


def write_key(path: Path, *, force: bool = False) -> bytes:
    """Create `path` holding a fresh key (hex), readable by its owner only; return the key."""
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


def run(args: argparse.Namespace) -> int:
    try:
        write_key(args.file, force=args.force)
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
