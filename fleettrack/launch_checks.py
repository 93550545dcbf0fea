"""A fleet's inputs, checked before any process starts, each in one line saying what to fix.

`check_spec` checks everything `fleettrack up` would hand the processes (numbers finite
and positive, ports, the signing key, the broker URL, the target capture and its
position stream) and gives back the warnings to show; `python -m sim` and `python -m
companion` run the checks of the flags they take.
"""

from __future__ import annotations

import logging
import math
import socket
from typing import TYPE_CHECKING

from fleettrack.ports import PortPlan, check_fleet_size

if TYPE_CHECKING:
    from fleettrack.launcher import FleetSpec


def check_positive(what: str, value: float | None, *, allow_none: bool = True,
                   allow_zero: bool = False) -> None:
    """ValueError (one line, what to pass) unless `value` is a finite positive number
    (or None where allowed, or 0 where allowed)."""
    if value is None:
        if allow_none:
            return
        raise ValueError(f"{what} is required")
    ok = isinstance(value, int | float) and math.isfinite(value) and (
        value >= 0 if allow_zero else value > 0)
    if not ok:
        need = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise ValueError(f"{what} must be {need}, got {value!r}")


def check_sysid(what: str, value: int | None) -> None:
    if value is not None and not 1 <= value <= 255:
        raise ValueError(f"{what} must be a MAVLink system id 1..255, got {value}")


def check_target_capture(path: str, scenario: object, sysid: int | None, *,
                         what: str = "--target-from") -> list[str]:
    """Check that a capture can fly as the target: a readable tlog with a position stream for
    `sysid` (else the busiest one), the path fitted as the simulator would. Returns the
    warnings that fit gives (zero fixes skipped, a capture shorter than the run ...);
    ValueError, one line, when it cannot be used."""
    from pathlib import Path as _Path

    from fleettrack.targets import capture_truth
    from fleettrack.tlog.reader import read_tlog
    from fleettrack.tlog.runs import tlog_verdict

    p = _Path(path)
    if not p.is_file():
        raise ValueError(f"{what} {path}: no such file; pass a .tlog capture")
    try:
        with p.open("rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot read: {exc.strerror}") from None
    verdict = tlog_verdict(read_tlog(p).counters, p.stat().st_size)
    if verdict is not None:
        raise ValueError(f"{what} {path}: {verdict}")
    warnings: list[str] = []

    class _Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            warnings.append(record.getMessage())

    handler = _Collect(logging.WARNING)
    log = logging.getLogger("fleettrack.targets")
    log.addHandler(handler)
    try:
        capture_truth(p, scenario, sysid)  # type: ignore[arg-type]
    finally:
        log.removeHandler(handler)
    return warnings


_LOOPBACK = {"127.0.0.1", "localhost", "0.0.0.0", "::1"}


def check_ports(spec: FleetSpec) -> PortPlan:
    """The fleet's size and port plan, checked before any process starts: at most
    `MAX_FLEET` followers, the plan inside 1024..65535, and the ground-station output
    not on one of the plan's ports. ValueError, one line, naming what to change."""
    check_fleet_size(spec.n, "fleet.uavs")
    try:
        plan = PortPlan(spec.base_port)
    except ValueError as exc:
        raise ValueError(f"--base-port: {exc}") from None
    try:
        plan = PortPlan(spec.base_port, spec.stations)
    except ValueError as exc:
        raise ValueError(f"--gcs-stations: {exc}") from None
    ports = plan.ports(spec.n)
    if spec.gcs is not None and spec.gcs[0] in _LOOPBACK and spec.gcs[1] in ports:
        raise ValueError(
            f"--gcs port {spec.gcs[1]} is {ports[spec.gcs[1]]}'s in the fleet's port plan "
            f"(--base-port {plan.base}: {plan.base}..{plan.top(spec.n)}); pass another --gcs "
            "port or another --base-port")
    return plan


def check_ports_free(plan: PortPlan, n: int, host: str = "127.0.0.1") -> None:
    """ValueError (one line) naming the first port of the plan that something else holds."""
    for port, role in plan.ports(n).items():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError as exc:
                raise ValueError(
                    f"--base-port {plan.base}: UDP port {port} ({role}) is in use on {host} "
                    f"({exc.strerror}); pass another --base-port, or none for a free range"
                ) from None


def check_tcp_port_free(what: str, port: int, host: str = "127.0.0.1") -> None:
    """ValueError (one line, what to pass) if a TCP server cannot listen on `host`:`port`
    (0, any free port, always can). Bound as aiohttp binds (SO_REUSEADDR), so a port
    only in TIME_WAIT counts as free, and one that another server listens on as taken."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            s.listen(1)
        except OSError as exc:
            raise ValueError(
                f"{what} {port}: TCP port {port} is in use on {host} ({exc.strerror}); "
                f"stop what serves on it, or pass another {what} port (0: any free one)"
            ) from None


def check_spec(spec: FleetSpec, scenario: object) -> list[str]:
    """Every input of a fleet, checked before any process starts: ValueError with a one-line
    message saying what to fix, else the warnings to show (the target capture's, and a
fusion rule flown beyond the fleet size it is known to be consistent at)."""
    from fleettrack.runtime import load_signing_key

    check_positive("--speed", spec.speed, allow_none=False)
    check_positive("--duration", spec.duration_s)
    if spec.run < 0:
        raise ValueError(f"--run must be >= 0, got {spec.run}")
    check_ports(spec)
    if spec.links not in ("hub", "direct"):
        raise ValueError(f"--links must be hub or direct, got {spec.links!r}")
    check_sysid("--target-sysid", spec.target_sysid)
    if spec.mqtt_url:  # no password in the URL; a credentials file only its owner reads
        from fleettrack.telemetry.credentials import mqtt_credentials_of
        from fleettrack.telemetry.mqtt import tls_options_of

        mqtt_credentials_of(spec.mqtt_url,
                            None if spec.mqtt_credentials is None else str(spec.mqtt_credentials))
        tls_options_of(spec.mqtt_url, None if spec.mqtt_ca is None else str(spec.mqtt_ca))
    if not spec.fleet_name or any(c in spec.fleet_name for c in "/+#"):
        raise ValueError(f"--fleet must be a non-empty name without '/', '+' or '#', "
                         f"got {spec.fleet_name!r}")
    if spec.signing_key is not None:
        load_signing_key(str(spec.signing_key))
    if spec.out_dir.exists() and not spec.out_dir.is_dir():
        raise ValueError(f"--out {spec.out_dir} is a file; pass a directory for the run")
    warnings: list[str] = []
    if spec.links == "direct" and (text := direct_link_warning(scenario)):
        warnings.append(text)
    fusion = getattr(scenario, "fusion", None)
    if fusion is not None:
        from fleettrack.evaluation.consistency import scale_warning

        scale = scale_warning(fusion.rule, scenario.n_uavs)  # type: ignore[attr-defined]
        if scale is not None:
            warnings.append(scale)
    target = getattr(scenario, "target", None)
    target_from = spec.target_from or getattr(target, "from_tlog", None)
    if target_from:
        sysid = spec.target_sysid or getattr(target, "tlog_sysid", None)
        if spec.duration_s is not None:
            from dataclasses import replace

            scenario = replace(scenario, duration_s=spec.duration_s,  # type: ignore[type-var]
                               score_from_s=min(scenario.score_from_s,  # type: ignore[attr-defined]
                                                spec.duration_s))
        what = "--target-from" if spec.target_from else "the scenario's target.from_tlog"
        warnings += check_target_capture(str(target_from), scenario, sysid, what=what)
    return warnings


def direct_link_warning(scenario: object) -> str | None:
    """Direct links: the hub forwards nothing, so it cuts and loses nothing either; what
    the scenario asks of it that is then not done, in one line (None: nothing)."""
    from fleettrack.core.types import FaultKind
    from fleettrack.faults import SCHEDULED_TYPES

    cuts = sorted({f.type for f in getattr(scenario, "faults", ())
                   if SCHEDULED_TYPES.get(f.type) is FaultKind.CN})
    loss = getattr(getattr(scenario, "links", None), "loss_p", 0.0) > 0
    if not cuts and not loss:
        return None
    what = ", ".join([f"its {c} faults" for c in cuts] + ["links.loss_p"] * loss)
    return (f"--links direct: the scenario's link faults are not applied ({what}): the "
            "simulator forwards nothing; cut or load the network's links instead "
            "(docs/direct-links.md)")
