"""The telemetry bus (MQTT): the ground's live view of the fleet, never the flight path.

- `topics`: topic tree, payload builders, schema validation, fault commands (pure).
- `mqtt`: `TelemetryClient`, the resilient asyncio connection (the only aiomqtt user).
- `broker`: embedded amqtt broker and a mosquitto helper on loopback.

Names are loaded lazily so that importing the pure parts (`topics`) never
pulls in aiomqtt or amqtt.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "TelemetryClient": "mqtt",
    "TelemetryStats": "mqtt",
    "TlsOptions": "mqtt",
    "Received": "mqtt",
    "parse_broker_url": "mqtt",
    "start_embedded_broker": "broker",
    "EmbeddedBroker": "broker",
    "MosquittoProcess": "broker",
    "Topics": "topics",
    "FaultCommand": "topics",
    "FaultCommandError": "topics",
    "PayloadError": "topics",
    "parse_fault_command": "topics",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
