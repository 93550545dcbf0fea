"""Cut a public capture down to what a target path needs, byte for byte.

    .venv/bin/python tests/data/trim_capture.py SOURCE.tlog OUT.tlog [SYSID]

Keeps the records (8-byte timestamp and raw packet, unchanged) of GLOBAL_POSITION_INT and
HEARTBEAT from system SYSID (default 1), so the vehicle type stays visible, and drops the
rest. How each file here was made, and its source and licence: tests/data/README.md.
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from fleettrack.tlog.reader import iter_tlog  # noqa: E402

KEEP = {"GLOBAL_POSITION_INT", "HEARTBEAT"}


def main() -> int:
    if len(sys.argv) not in (3, 4):
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    source, out = sys.argv[1], Path(sys.argv[2])
    sysid = int(sys.argv[3]) if len(sys.argv) == 4 else 1
    kept = 0
    with out.open("wb") as f:
        for rec in iter_tlog(source):
            msg = rec.msg
            if msg is not None and msg.get_type() in KEEP and msg.get_srcSystem() == sysid:
                f.write(struct.pack(">Q", rec.t_us) + rec.raw)
                kept += 1
    print(f"{out}: {kept} records of system {sysid} ({out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
