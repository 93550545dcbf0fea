"""Regenerate the Python module of the fleettrack dialect with pymavlink's mavgen.

    python -m fleettrack.mavlink.regenerate            # into fleettrack/mavlink/generated/
    python -m fleettrack.mavlink.regenerate --out DIR  # somewhere else (tests compare)

`fleettrack.xml` includes `common.xml`; that file and its own includes
(standard.xml, minimal.xml) are taken from the installed pymavlink, copied next
to a copy of our XML in a temporary directory, and mavgen (MAVLink 2.0 wire
protocol, Python, with XML schema validation) writes `fleettrack.py`.
The output names only the XML basenames, so it does not depend on where it
was generated; it does depend on the pymavlink version (regenerate after an
upgrade; `tests/test_codec.py` checks the committed module is current).

This module must not import the generated module (it has to run when that
module is missing or stale), so neither does `fleettrack/mavlink/__init__.py`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import re
import shutil
import sys
import tempfile
from pathlib import Path

logger = logging.getLogger(__name__)

HERE = Path(__file__).resolve().parent
DIALECT_XML = HERE / "fleettrack.xml"
GENERATED_DIR = HERE / "generated"
MODULE_NAME = "fleettrack.py"

INIT_TEXT = '''"""Output of pymavlink's mavgen for fleettrack.xml (MAVLink 2.0). DO NOT EDIT.

Regenerate with `python -m fleettrack.mavlink.regenerate` (or `make dialect`).
Only `fleettrack.mavlink.codec` imports this package.
"""
'''


class RegenerateError(RuntimeError):
    """mavgen refused the dialect (validation, duplicate ids or names, ...)."""


def message_definitions_dir() -> Path:
    """Directory of the installed pymavlink's MAVLink 2 message definitions (common.xml)."""
    import pymavlink

    root = Path(pymavlink.__file__).resolve().parent
    for candidate in (root / "message_definitions" / "v1.0", root / "dialects" / "v20"):
        if (candidate / "common.xml").is_file():
            return candidate
    raise RegenerateError(f"no common.xml under {root}")


_INCLUDE = re.compile(r"<include>\s*([^<\s]+)\s*</include>")


def _copy_with_includes(xml: Path, src_dir: Path, dst_dir: Path) -> None:
    """Copy the XML files `xml` includes (transitively) from src_dir into dst_dir."""
    pending = _INCLUDE.findall(xml.read_text(encoding="utf-8"))
    while pending:
        name = pending.pop()
        target = dst_dir / name
        if target.exists():
            continue
        source = src_dir / name
        if not source.is_file():
            raise RegenerateError(f"{xml.name} includes {name}, not found in {src_dir}")
        shutil.copyfile(source, target)
        pending.extend(_INCLUDE.findall(source.read_text(encoding="utf-8")))


def regenerate(out_dir: Path = GENERATED_DIR, xml: Path = DIALECT_XML) -> Path:
    """Generate `out_dir/fleettrack.py` and `out_dir/__init__.py`; return the module path."""
    from pymavlink.generator import mavgen, mavparse

    out_dir.mkdir(parents=True, exist_ok=True)
    module = out_dir / MODULE_NAME
    with tempfile.TemporaryDirectory(prefix="fleettrack-mavgen-") as tmp:
        work = Path(tmp)
        shutil.copyfile(xml, work / xml.name)
        _copy_with_includes(xml, message_definitions_dir(), work)
        opts = mavgen.Opts(
            output=str(work / MODULE_NAME),
            wire_protocol=mavparse.PROTOCOL_2_0,
            language="Python3",
            validate=True,
        )
        chatter = io.StringIO()
        try:
            with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
                ok = mavgen.mavgen(opts, [str(work / xml.name)])
        except SystemExit as exc:  # mavgen calls exit() on some validation errors
            raise RegenerateError(f"mavgen exited ({exc.code}):\n{chatter.getvalue()}") from exc
        if not ok or not (work / MODULE_NAME).is_file():
            raise RegenerateError(f"mavgen failed:\n{chatter.getvalue()}")
        logger.debug("mavgen output:\n%s", chatter.getvalue())
        shutil.copyfile(work / MODULE_NAME, module)
    (out_dir / "__init__.py").write_text(INIT_TEXT, encoding="utf-8")
    return module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=GENERATED_DIR, help="output directory")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        module = regenerate(args.out)
    except RegenerateError as exc:
        logger.error("%s", exc)
        return 1
    logger.info("generated %s", module)
    return 0


if __name__ == "__main__":
    sys.exit(main())
