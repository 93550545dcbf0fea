"""Peers that fall silent stop getting streams: an address that sent one packet long ago
is not streamed to for the rest of the run (about 7 KB/s a vehicle before), while the
fixed ground output (--gcs) never expires and a peer that talks again is served again."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fleettrack.mavlink.geo import Home
from fleettrack.ports import PortPlan
from sim.links import PeerLinks
from tests.test_sim_guided_live import UAV, Station, d, plain_sim_running


def test_expire_forgets_silent_peers_but_never_the_fixed_output() -> None:
    links = PeerLinks({}, Home(47.0, 8.0, 400.0), None, lambda *a, **k: None,  # type: ignore[arg-type]
                      peer_timeout_s=5.0)
    gcs, station, fresh = ("127.0.0.1", 14550), ("127.0.0.1", 40001), ("127.0.0.1", 40002)
    links.ground = {gcs: None, station: None, fresh: None}
    links.heard = {station: 100.0, fresh: 104.0}
    links.expire(105.5)
    assert list(links.ground) == [gcs, fresh] and links.peers["expired"] == 1
    links.expire(1e6)
    assert list(links.ground) == [gcs] and links.peers["expired"] == 2


@pytest.fixture
def short_timeout_sim(tmp_path: Path) -> Iterator[PortPlan]:
    with plain_sim_running(tmp_path, "--peer-timeout", "1") as plan:
        yield plan


def _quiet_for(st: Station, quiet_s: float, within_s: float) -> bool:
    """True once nothing has arrived for `quiet_s`, trying for `within_s` at most."""
    deadline = time.monotonic() + within_s
    last = time.monotonic()
    while time.monotonic() < deadline:
        if st.poll():
            last = time.monotonic()
        elif time.monotonic() - last >= quiet_s:
            return True
    return False


@pytest.mark.slow
@pytest.mark.io
def test_a_silent_station_gets_no_more_streams_and_is_served_when_it_talks_again(
        short_timeout_sim: PortPlan) -> None:
    st = Station(short_timeout_sim.autopilot(UAV))
    try:
        hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
        st.wait(lambda m: m.get_type() == "HEARTBEAT", 30.0, every=lambda: hb)
        # silent from here on: the vehicle's 1 Hz HEARTBEAT and its streams stop coming
        assert _quiet_for(st, quiet_s=2.5, within_s=15.0), "streams went on to a silent peer"
        st.send(hb)
        st.wait(lambda m: m.get_type() == "HEARTBEAT", 5.0)
    finally:
        st.close()
