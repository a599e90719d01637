"""Bounded work on a real `mavswarm vehicle` (docs/mavlink.md, "Bounded work"): one 64 KB datagram
of PARAM_REQUEST_LIST frames, 900 idle peers, 10^4 hostile datagrams and a 2 s SIGSTOP neither
stall its telemetry nor fire a failsafe. Figures (CPU) are in bench/fuzz_vehicle.py."""

from __future__ import annotations

import signal
import socket
import time

import numpy as np
import pytest

from tests.fuzz import hostile_datagrams
from tests.procs import VehicleProc, connect, drain, key_file, mav, wait_msg
from vehicles.commands import FlightMode
from vehicles.mavlink_io import px4_custom_mode
from vehicles.params import PAPER_QUAD

pytestmark = pytest.mark.integration

SYSID = 8
SPEEDUP = 4.0
HOLD_MODE, OFFBOARD_MODE = px4_custom_mode(FlightMode.HOLD), px4_custom_mode(FlightMode.OFFBOARD)
NAN = float("nan")


def command(conn, cmd: int, *params: float):
    conn.mav.command_long_send(SYSID, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
    return wait_msg(conn, "COMMAND_ACK", 30, lambda m: m.command == cmd)


def take_off(conn) -> float:
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
    assert command(conn, mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7).result == mav.MAV_RESULT_ACCEPTED
    wait_msg(conn, "HEARTBEAT", 60, lambda m: m.custom_mode == HOLD_MODE and m.base_mode & 128)
    return -wait_msg(conn, "LOCAL_POSITION_NED", 60, lambda m: m.z < -1.9 and abs(m.vz) < 0.03).z


def counter(conn, name: str) -> int:
    return wait_msg(conn, "NAMED_VALUE_INT", 30, lambda m: m.name == name).value


class Watch:
    """What the ground station sees while something else happens: LOCAL_POSITION_NED arrivals
    (wall time, sim stamp, height), heartbeats and STATUSTEXTs; it keeps sending heartbeats."""

    def __init__(self, conn) -> None:
        self.conn = conn
        self.wall: list[float] = []
        self.stamps: list[int] = []
        self.z: list[float] = []
        self.modes: list[int] = []
        self.texts: list[str] = []
        self.named: dict[str, list[int]] = {}
        self._hb = 0.0

    def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if time.monotonic() >= self._hb:
                self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, 8, 0, 0, 4)
                self._hb = time.monotonic() + 0.2
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.05))
            if m is None:
                continue
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.wall.append(time.monotonic())
                self.stamps.append(m.time_boot_ms)
                self.z.append(-m.z)
            elif kind == "HEARTBEAT" and m.get_srcSystem() == SYSID:
                self.modes.append(m.custom_mode)
            elif kind == "STATUSTEXT":
                self.texts.append(m.text)
            elif kind == "NAMED_VALUE_INT":
                self.named.setdefault(m.name, []).append(m.value)

    @property
    def max_gap_s(self) -> float:
        return float(np.max(np.diff(self.wall))) if len(self.wall) > 1 else float("inf")

    @property
    def rate_share(self) -> float:
        """Samples received / samples the 50 Hz stream sent over the same simulated span."""
        span = (self.stamps[-1] - self.stamps[0]) / 20.0 + 1.0
        return len(set(self.stamps)) / span


@pytest.fixture(scope="module")
def signed_hover(tmp_path_factory):
    """A signed vehicle hovering in HOLD at 2 m, with its signed ground station."""
    path, key = key_file(tmp_path_factory.mktemp("key"))
    with VehicleProc(SYSID, speedup=SPEEDUP, extra=["--signing-key", str(path)]) as v:
        gcs = connect(v.port, signing=key)
        v.wait_ready(gcs)
        z0 = take_off(gcs)
        yield v, gcs, z0
        gcs.close()
        assert v.stop() == 0, v.logs()
        assert "Traceback" not in v.logs()


def test_one_64kb_datagram_of_param_list_requests_is_capped_and_paced(signed_hover):
    v, gcs, z0 = signed_hover
    drain(gcs)
    dropped0 = counter(gcs, "RX_DROPPED")
    frame = bytes(mav.MAVLink_param_request_list_message(SYSID, 1).pack(mav.MAVLink(None, 255, 42)))
    n_frames = 65507 // len(frame)
    asker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    asker.bind(("127.0.0.1", 0))
    asker.setblocking(False)
    watch = Watch(gcs)
    try:
        watch.run(0.5)
        asker.sendto(frame * n_frames, ("127.0.0.1", v.port))
        watch.run(3.0)
        rx = mav.MAVLink(None)
        values = []
        while True:
            try:
                data = asker.recv(65535)
            except BlockingIOError:
                break
            values += [m for m in rx.parse_buffer(data) or [] if m.get_type() == "PARAM_VALUE"]
    finally:
        asker.close()
    print(f"64 KB datagram ({n_frames} frames): telemetry gap {watch.max_gap_s * 1e3:.0f} ms, "
          f"{len(values)} PARAM_VALUE back")
    assert watch.max_gap_s < 0.5
    assert sorted(m.param_index for m in values) == list(range(values[0].param_count))  # one list, whole
    assert counter(gcs, "RX_DROPPED") - dropped0 >= n_frames - 32
    assert set(watch.modes) == {HOLD_MODE} and max(abs(z - z0) for z in watch.z) < 0.1


def test_900_idle_peers_are_capped_and_the_signed_ground_station_keeps_its_telemetry(signed_hover):
    v, gcs, z0 = signed_hover
    drain(gcs)
    evicted0 = counter(gcs, "PEER_EVICT")
    hb = bytes(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 4, 3).pack(mav.MAVLink(None, 254, 1)))
    watch = Watch(gcs)
    watch.run(0.3)
    idle = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(900)]
    try:
        for k, s in enumerate(idle):  # each from its own port, once, then silent
            s.sendto(hb, ("127.0.0.1", v.port))
            if k % 30 == 29:
                watch.run(0.02)  # ~1500 a second: more at once would overflow the vehicle's socket buffer
        watch.run(3.0)
    finally:
        for s in idle:
            s.close()
    evicted = counter(gcs, "PEER_EVICT") - evicted0
    print(f"900 idle peers: {evicted} evicted, at most {max(watch.named['PEERS'])} peers, ground station "
          f"telemetry {100 * watch.rate_share:.1f} % of 50 Hz, gap {watch.max_gap_s * 1e3:.0f} ms")
    assert max(watch.named["PEERS"]) == 32 and evicted >= 800  # capped (a datagram or two may be lost)
    assert watch.rate_share >= 0.95 and watch.max_gap_s < 0.5
    assert set(watch.modes) == {HOLD_MODE} and max(abs(z - z0) for z in watch.z) < 0.1


def test_10k_hostile_datagrams_against_an_airborne_vehicle():
    datagrams = hostile_datagrams(np.random.default_rng(10), 10_000, SYSID)
    with VehicleProc(SYSID, speedup=SPEEDUP) as v:  # open: every parser behind the signature check is hit
        gcs = connect(v.port)
        v.wait_ready(gcs)
        z0 = take_off(gcs)
        drain(gcs)
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(30)]
        watch = Watch(gcs)
        try:
            watch.run(0.3)
            for i, d in enumerate(datagrams):
                socks[i % len(socks)].sendto(d, ("127.0.0.1", v.port))
                if i % 40 == 39:
                    watch.run(0.04)  # ~1000 datagrams a second, the ground station listening
            watch.run(1.0)
        finally:
            for s in socks:
                s.close()
        print(f"10^4 hostile datagrams: telemetry {100 * watch.rate_share:.1f} % of 50 Hz, gap "
              f"{watch.max_gap_s * 1e3:.0f} ms, height within {max(abs(z - z0) for z in watch.z) * 100:.1f} cm")
        assert v.proc.poll() is None, v.logs()
        assert watch.rate_share >= 0.95
        assert max(abs(z - z0) for z in watch.z) < 0.1
        assert set(watch.modes) == {HOLD_MODE}
        assert counter(gcs, "RX_MALFORM") > 1000
        gcs.close()
        assert v.stop() == 0, v.logs()
        assert "Traceback" not in v.logs()


def test_a_vehicle_stopped_for_2_s_does_not_failsafe():
    """SIGSTOP 2 s while in OFFBOARD (8 simulated s at speed-up 4: past both failsafe timeouts):
    the host replays the time it lost, and the replay counts as deaf time, not as silence."""
    with VehicleProc(SYSID, speedup=SPEEDUP) as v:
        gcs = connect(v.port)
        v.wait_ready(gcs)
        take_off(gcs)
        hover = [PAPER_QUAD.hover_omega_rad_s / PAPER_QUAD.omega_max_rad_s] * 4 + [0.0] * 4
        sent = [0.0]

        def stream(seconds: float, watch: Watch) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                if time.monotonic() - sent[0] >= 0.02:
                    gcs.mav.set_actuator_control_target_send(0, 0, SYSID, 1, hover)
                    sent[0] = time.monotonic()
                watch.run(0.02)

        watch = Watch(gcs)
        stream(0.3, watch)
        assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mav.MAV_RESULT_ACCEPTED
        stream(1.0, watch)
        assert watch.modes[-1] == OFFBOARD_MODE
        t_before = watch.stamps[-1]
        v.proc.send_signal(signal.SIGSTOP)
        try:
            stream(2.0, watch)  # setpoints and heartbeats keep coming, into its socket's queue
        finally:
            v.proc.send_signal(signal.SIGCONT)
        stream(3.0, watch)
        assert watch.stamps[-1] - t_before > 15_000  # it did replay the lost time (sim ms)
        failsafes = [t for t in watch.texts if "ailsafe" in t]
        assert not failsafes, failsafes
        assert watch.modes[-1] == OFFBOARD_MODE and all(m == OFFBOARD_MODE for m in watch.modes[-5:])
        gcs.close()
        assert v.stop() == 0, v.logs()
