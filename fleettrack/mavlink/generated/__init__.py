"""Output of pymavlink's mavgen for fleettrack.xml (MAVLink 2.0), and the light-frame
decoders written from its tables (`light.py`). DO NOT EDIT.

Regenerate with `python -m fleettrack.mavlink.regenerate` (or `make dialect`).
Only the modules of `fleettrack.mavlink` import this package.
"""
