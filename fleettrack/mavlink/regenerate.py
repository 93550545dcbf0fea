"""Regenerate the Python module of the fleettrack dialect with pymavlink's mavgen.

    python -m fleettrack.mavlink.regenerate            # into fleettrack/mavlink/generated/
    python -m fleettrack.mavlink.regenerate --out DIR  # somewhere else (tests compare)

`fleettrack.xml` includes `common.xml`; that file and its own includes
(standard.xml, minimal.xml) are taken from the installed pymavlink, copied next
to a copy of our XML in a temporary directory, and mavgen (MAVLink 2.0 wire
protocol, Python, with XML schema validation) writes `fleettrack.py`. From that
module's tables, `light.py` is then written: one light-frame class and decoder for
each message of `LIGHT_MESSAGES` (what `Codec(light_ids=...)` may ask for).
The output names only the XML basenames, so it does not depend on where it
was generated; it does depend on the pymavlink version (regenerate after an
upgrade; `tests/test_codec.py` checks the committed module is current).

This module must not import the generated module (it has to run when that
module is missing or stale), so neither does `fleettrack/mavlink/__init__.py`.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import logging
import re
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

HERE = Path(__file__).resolve().parent
DIALECT_XML = HERE / "fleettrack.xml"
GENERATED_DIR = HERE / "generated"
MODULE_NAME = "fleettrack.py"

LIGHT_NAME = "light.py"

INIT_TEXT = '''"""Output of pymavlink's mavgen for fleettrack.xml (MAVLink 2.0), and the light-frame
decoders written from its tables (`light.py`). DO NOT EDIT.

Regenerate with `python -m fleettrack.mavlink.regenerate` (or `make dialect`).
Only the modules of `fleettrack.mavlink` import this package.
"""
'''

LIGHT_MESSAGES = ("FOLLOW_TARGET", "LOCAL_POSITION_NED")
"""The messages with a generated light frame: what a lockstep companion reads every step
besides estimates (`codec.TICK_MESSAGES`). A message with a char field cannot be one."""

LIGHT_HEADER = '''"""Light-frame decoders of the fleettrack dialect. DO NOT EDIT: generated.

Written by `python -m fleettrack.mavlink.regenerate` (or `make dialect`) from the tables
of the generated `fleettrack.py`, for the messages of `regenerate.LIGHT_MESSAGES`.
Each `decode_<name>(frame, signed)` gives the `LightFrame` of one whole MAVLink 2 frame
(FrameError if its length or CRC is wrong), with the values pymavlink's message has:
fields in the order the message's constructor takes them, arrays as tuples.
"""

from __future__ import annotations

from typing import Any

from fleettrack.mavlink.frames import LightFrame
from fleettrack.mavlink.framing import LAYOUTS
from fleettrack.mavlink.generated import fleettrack as dialect

_new = object.__new__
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


def light_source(dialect: Any, names: tuple[str, ...] = LIGHT_MESSAGES) -> str:
    """The text of `light.py` for the messages `names` of a generated dialect module."""
    parts = [LIGHT_HEADER]
    table = []
    for name in names:
        cls = getattr(dialect, f"MAVLink_{name.lower()}_message")
        if "char" in cls.fieldtypes:
            raise RegenerateError(f"{name} has a char field: it cannot have a light frame")
        lengths = list(cls.lengths)
        starts = [sum(lengths[:k]) for k in range(len(lengths))]
        sets = [f"    m.{field} = items[{starts[o]}]" if lengths[o] == 1
                else f"    m.{field} = items[{starts[o]}:{starts[o] + lengths[o]}]"
                for field, o in zip(cls.fieldnames, cls.orders, strict=True)]
        light = "".join(w.capitalize() for w in name.split("_")) + "Frame"
        slots = ", ".join(f'"{f}"' for f in cls.fieldnames)
        lower = name.lower()
        parts.append(f"""

class {light}(LightFrame):
    __slots__ = ({slots},)
    msgname = "{name}"
    msgid = dialect.MAVLINK_MSG_ID_{name}


_unpack_{lower} = LAYOUTS[dialect.MAVLINK_MSG_ID_{name}].unpack


def decode_{lower}(frame: bytes, signed: bool) -> Any:
    items = _unpack_{lower}(frame, signed)
    m = _new({light})
{chr(10).join(sets)}
    m._frame = frame
    m._signed = False
    m._link_id = None
    return m
""")
        table.append(f"    dialect.MAVLINK_MSG_ID_{name}: decode_{lower},")
    parts.append("\n\nDECODERS: dict[int, Any] = {\n" + "\n".join(table) + "\n}\n")
    return "".join(parts)


def _load(module: Path) -> Any:
    """The generated dialect module at `module`, loaded on its own (not as the package)."""
    spec = importlib.util.spec_from_file_location("_fleettrack_mavgen_output", module)
    assert spec is not None and spec.loader is not None
    loaded = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loaded)
    return loaded


def regenerate(out_dir: Path = GENERATED_DIR, xml: Path = DIALECT_XML) -> Path:
    """Generate `out_dir/fleettrack.py`, `out_dir/light.py` and `out_dir/__init__.py`;
    return the dialect module's path."""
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
    (out_dir / LIGHT_NAME).write_text(light_source(_load(module)), encoding="utf-8")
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
