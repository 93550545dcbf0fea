"""Split the image's lock for the Dockerfile's deps stage.

    python3 split_lock.py pyproject.toml image.txt OUT_DIR

requirements/image.txt (`make lock`) pins, with their hashes, the runtime
dependencies and the build backend. This writes into OUT_DIR:

- build.txt    the build backend (pyproject's [build-system] requires), hashed;
- runtime.txt  every other pin, hashed, for the download of the wheels;
- pins.txt     the same pins without hashes, for the install from those wheels.

Standard library only: it runs on the bare base image.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

# One requirement of a pip-compile file: `name==version` and its `\`-continued lines.
_BLOCK = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)((?:[^\n]*\\\n)*[^\n]*)$", re.M)
_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    pyproject, lock, out = Path(argv[0]), Path(argv[1]), Path(argv[2])
    requires = tomllib.loads(pyproject.read_text())["build-system"]["requires"]
    backend = {canonical(m.group(1)) for r in requires if (m := _NAME.match(r))}
    blocks = _BLOCK.findall(lock.read_text())
    if not blocks:
        print(f"{lock}: no pinned requirement (expected pip-compile's output)", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    build = [f"{n}=={v}{rest}" for n, v, rest in blocks if canonical(n) in backend]
    runtime = [(n, v, rest) for n, v, rest in blocks if canonical(n) not in backend]
    (out / "build.txt").write_text("\n".join(build) + "\n")
    (out / "runtime.txt").write_text("".join(f"{n}=={v}{rest}\n" for n, v, rest in runtime))
    (out / "pins.txt").write_text("".join(f"{n}=={v}\n" for n, v, _ in runtime))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
