"""The service's link with MAVLink 2 signing, against real signed vehicles: it flies one, its
.tlog reads back, a link without the key is refused, and 10^4 hostile datagrams from the
vehicle's own address (through a UDP proxy) neither crash its parser nor move its telemetry."""

from __future__ import annotations

import math
import os
import socket
import threading
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

from gcs.links.mavlink.link import CommandTimeout, FlightMode, LinkConfig, MavlinkLink
from gcs.links.mavlink.peek import split_frames
from gcs.links.mavlink.tlog import RecordingLink, TlogWriter
from tests.fuzz import hostile_datagrams
from tests.procs import VehicleProc, key_file, mav
from vehicles.mavlink_signing import SigningKey

pytestmark = pytest.mark.integration

SYSID = 9
READY_S, WAIT_S = 60.0, 30.0


def hover(link: MavlinkLink) -> float:
    link.arm()
    link.takeoff(2.0)
    deadline = time.monotonic() + WAIT_S
    t = -math.inf
    while time.monotonic() < deadline:
        tel = link.wait_telemetry_after(t, WAIT_S)
        t = tel.t_sim_s
        if tel.mode is FlightMode.HOLD and abs(tel.p_enu_m[2] - 2.0) < 0.05 and np.linalg.norm(tel.v_enu_m_s) < 0.03:
            return float(tel.p_enu_m[2])
    raise AssertionError("no hover at 2 m")


def test_a_signed_link_flies_a_signed_vehicle_and_its_tlog_reads_back(tmp_path):
    path, secret = key_file(tmp_path)
    key = SigningKey(secret)
    tlog = tmp_path / "vehicle.tlog"
    with VehicleProc(SYSID, speedup=4, extra=["--signing-key", str(path)]) as v, \
            RecordingLink(SYSID, v.port, config=LinkConfig(signing=key), tlog=TlogWriter(tlog)) as link:
        link.wait_connected(READY_S)
        hover(link)
        link.set_param("MIS_TAKEOFF_ALT", 2.5)
        link.land()
        assert link.rx_unauthenticated == 0
        # Signed frames take the fast decoder (the verifier's check), not pymavlink's byte-wise parser.
        assert link.slow_decodes == 0 and sum(link.rx_counts.values()) > 100
    # The .tlog has both directions, every frame signed; pymavlink reads it (no key needed to read).
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    kinds, signed, total = set(), 0, 0
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
        total += 1
        signed += bool(m.get_header().incompat_flags & 1)
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_LONG", "COMMAND_ACK", "PARAM_SET"} <= kinds
    assert signed == total > 100


def test_a_link_without_the_key_is_refused_and_told_why(tmp_path):
    path, _ = key_file(tmp_path)
    with VehicleProc(SYSID, speedup=4, extra=["--signing-key", str(path)]) as v, \
            MavlinkLink(SYSID, v.port, config=LinkConfig(command_tries=2)) as link:
        link.wait_connected(READY_S)  # telemetry is open: it is signed, readable without the key
        with pytest.raises(CommandTimeout):
            link.arm()
        assert any("unsigned COMMAND_LONG 400" in text for _, _, text in link.statustexts)
        assert not link.telemetry().armed


class Proxy:
    """A UDP relay between a link and a vehicle (the link sees the relay as the vehicle), which
    also sends hostile datagrams to the link from that same address."""

    def __init__(self, vehicle_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.link: tuple[str, int] | None = None
        self.positions = 0  # LOCAL_POSITION_NED frames relayed to the link
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            if addr == self.vehicle:
                if self.link is not None:
                    self.positions += sum(f.msgid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
                                          for f in split_frames(data) or [])
                    self.sock.sendto(data, self.link)
            else:
                self.link = addr
                self.sock.sendto(data, self.vehicle)

    def inject(self, datagram: bytes) -> None:
        assert self.link is not None
        self.sock.sendto(datagram, self.link)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.sock.close()


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "open"])
def test_10k_hostile_datagrams_from_the_vehicle_address_against_the_link(tmp_path, signed):
    path, secret = key_file(tmp_path)
    datagrams = hostile_datagrams(np.random.default_rng(11), 10_000, 255, source=SYSID)
    extra = ["--signing-key", str(path)] if signed else []
    config = LinkConfig(signing=SigningKey(secret) if signed else None)
    with VehicleProc(SYSID, speedup=4, extra=extra) as v:
        proxy = Proxy(v.port)
        try:
            with MavlinkLink(SYSID, proxy.port, config=config) as link:
                link.wait_connected(READY_S)
                z0 = hover(link)
                decoded0, relayed0 = link.rx_counts.get("LOCAL_POSITION_NED", 0), proxy.positions
                zs = []
                for i, d in enumerate(datagrams):
                    proxy.inject(d)
                    if i % 50 == 49:
                        time.sleep(0.03)  # ~1500 datagrams a second
                        tel = link.telemetry()
                        zs.append(float(tel.p_enu_m[2]) if tel is not None else math.nan)
                time.sleep(0.5)
                decoded = link.rx_counts.get("LOCAL_POSITION_NED", 0) - decoded0
                relayed = proxy.positions - relayed0
                print(f"link ({'signed' if signed else 'open'}): {decoded} of {relayed} positions taken, "
                      f"{link.rx_unauthenticated} frames refused, height within "
                      f"{np.nanmax(np.abs(np.array(zs) - z0)) * 100:.1f} cm")
                assert link._thread.is_alive() and link.connected  # no crash
                assert decoded >= 0.95 * relayed
                if signed:  # only signed frames are the vehicle's: forged telemetry never gets in
                    assert link.rx_unauthenticated > 100
                    assert max(abs(z - z0) for z in zs) < 0.1
                    assert link.telemetry().mode is FlightMode.HOLD
        finally:
            proxy.close()
        assert v.stop() == 0, v.logs()
