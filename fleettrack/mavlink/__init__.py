"""MAVLink for fleettrack: the project dialect, its generated module and the sans-IO codec.

- `fleettrack.xml`: the dialect (includes common.xml); `generated/`: mavgen's output,
  rebuilt by `python -m fleettrack.mavlink.regenerate`.
- `codec`: bytes in, messages out (and back), with counters; conversions to and from
  the core's value types. The only module that imports the generated dialect.
- `geo`: the local ENU frame around a home point.
- `ids`: system and component id conventions.

Nothing is imported here, so that `regenerate` runs even when `generated/` is stale.
"""
