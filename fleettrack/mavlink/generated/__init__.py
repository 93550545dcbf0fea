"""Output of pymavlink's mavgen for fleettrack.xml (MAVLink 2.0). DO NOT EDIT.

Regenerate with `python -m fleettrack.mavlink.regenerate` (or `make dialect`).
Only `fleettrack.mavlink.codec` imports this package.
"""
