"""Drive a simulated vehicle from MAVSDK: connect, arm, take off, go to a point, land.

`python -m sim --plain` flies eight SITL-like autopilots, no companion; MAVSDK talks to UAV
1's autopilot port as to ArduCopter SITL. The simulator runs on free ports until the end.

    .venv/bin/python examples/drive_with_mavsdk.py
"""

import asyncio
import subprocess
import sys
import tempfile
from pathlib import Path

from mavsdk_grpc import System

from fleettrack.launcher import free_base_port
from fleettrack.ports import PortPlan
from fleettrack.telemetry.broker import free_port

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
DEG_PER_M = 1 / 111_195.0  # of latitude


async def drive(url: str) -> None:
    drone = System(port=free_port())  # its mavsdk_server's gRPC port; it stops at exit
    await drone.connect(system_address=url)
    tel = drone.telemetry  # each wait: the first update of a stream that says so
    await anext(h async for h in tel.health() if h.is_global_position_ok and h.is_home_position_ok)
    home = await anext(tel.home())
    print(f"connected to {url}, healthy; home {home.latitude_deg:.6f} {home.longitude_deg:.6f}")
    await drone.action.set_takeoff_altitude(5.0)
    await drone.action.arm()
    await drone.action.takeoff()
    await anext(p async for p in tel.position() if p.relative_altitude_m > 4.7)
    print("armed and took off to 5 m")
    north = home.latitude_deg + 10 * DEG_PER_M  # 10 m north, 5 m above home
    await drone.action.goto_location(north, home.longitude_deg, home.absolute_altitude_m + 5, 0)
    await anext(p async for p in tel.position() if abs(p.latitude_deg - north) < DEG_PER_M)
    print("went 10 m north")
    await drone.action.land()
    await anext(flying async for flying in tel.in_air() if not flying)
    print("landed")


def main() -> None:
    plan = PortPlan(free_base_port(8))
    with tempfile.TemporaryDirectory() as out, subprocess.Popen(
            [sys.executable, "-m", "sim", "--plain", "--scenario", str(PAPER), "--duration",
             "300", "--base-port", str(plan.base), "--wait-followers", "0", "--gcs", "none",
             "--out", out], stderr=subprocess.DEVNULL) as sim:
        try:  # the whole flight within two minutes
            url = f"udpout://127.0.0.1:{plan.autopilot(1)}"
            asyncio.run(asyncio.wait_for(drive(url), timeout=120))
        finally:
            sim.terminate()  # and the `with` waits for it to stop


if __name__ == "__main__":
    main()
