"""A signed `mavswarm vehicle` over real UDP: 10^4 forged, unsigned and replayed state-changing
messages change nothing, its own frames are all signed, and strangers' heartbeats do not mask
the loss of the signed ground station (docs/mavlink.md, "Signing")."""

from __future__ import annotations

import math
import random
import socket
import time

import numpy as np
import pytest

from tests.procs import VehicleProc, connect, drain, key_file, mav, udp_drops, wait_msg
from vehicles.commands import FlightMode
from vehicles.mavlink_io import px4_custom_mode
from vehicles.mavlink_out import COUNTERS
from vehicles.mavlink_signing import key_from_passphrase
from vehicles.params import PAPER_QUAD

pytestmark = pytest.mark.integration

SYSID = 7
SPEEDUP = 4.0
N_ATTACK = 10_000
HOLD_MODE, LAND_MODE = px4_custom_mode(FlightMode.HOLD), px4_custom_mode(FlightMode.LAND)
NAN = float("nan")


def command(conn, cmd: int, *params: float):
    conn.mav.command_long_send(SYSID, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
    return wait_msg(conn, "COMMAND_ACK", 30, lambda m: m.command == cmd)


def counters(conn) -> dict[str, int]:
    """One whole set of the vehicle's NAMED_VALUE_INT counters (one stamp)."""
    got: dict[int, dict[str, int]] = {}

    def whole(m) -> bool:
        d = got.setdefault(m.time_boot_ms, {})
        d[m.name] = m.value
        return len(d) == len(COUNTERS)
    m = wait_msg(conn, "NAMED_VALUE_INT", 30, whole)
    return got[m.time_boot_ms]


def param(conn, name: str) -> float:
    conn.mav.param_request_read_send(SYSID, 1, name.encode(), -1)
    return wait_msg(conn, "PARAM_VALUE", 20, lambda m: m.param_id == name).param_value


def set_param(conn, name: str, value: float) -> bytes:
    """PARAM_SET, signed by ``conn``; returns the frame as sent (to replay it later)."""
    frame = bytes(mav.MAVLink_param_set_message(SYSID, 1, name.encode(), value, 9).pack(conn.mav))
    conn.mav.seq = (conn.mav.seq + 1) % 256
    conn.write(frame)
    wait_msg(conn, "PARAM_VALUE", 20, lambda m: m.param_id == name and m.param_value == pytest.approx(value))
    return frame


def attack_messages(rng: random.Random, replays: list[bytes]) -> list[bytes]:
    """Commands, setpoints, mode changes, parameter writes and SETUP_SIGNING, unsigned or signed
    with another key (on the ground station's own system/component ids), and replays."""
    unsigned = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    wrong = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    wrong.signing.secret_key = key_from_passphrase("an-attacker-guess-1234")
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = 1 << 40  # far ahead of the real stream (must not lock it out)

    def any_message():
        k = rng.randrange(9)
        if k == 0:
            return mav.MAVLink_command_long_message(SYSID, 1, 400, 0, rng.choice([0, 1]), 21196, 0, 0, 0, 0, 0)
        if k == 1:
            cmd = rng.choice([mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_DO_SET_MODE,
                              mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_DO_FLIGHTTERMINATION])
            return mav.MAVLink_command_int_message(SYSID, 1, 0, cmd, 0, 0, 1, rng.choice([4, 6]), 6, 0, 0, 0, 50.0)
        if k == 2:
            return mav.MAVLink_set_actuator_control_target_message(0, 0, SYSID, 1, [0.0] * 8)
        if k == 3:
            q = [math.cos(0.3), math.sin(0.3), 0.0, 0.0]
            return mav.MAVLink_set_attitude_target_message(0, SYSID, 1, 7, q, 0, 0, 0, rng.random())
        if k == 4:
            return mav.MAVLink_set_mode_message(SYSID, 1, rng.choice([LAND_MODE, 6 << 16]))
        if k in (5, 6):
            name, value = rng.choice([(b"COM_OF_LOSS_T", 100.0), (b"COM_DL_LOSS_T", 1000.0), (b"SIM_SPEEDUP", 5.0),
                                      (b"COM_OF_TIMED", 2.0), (b"MIS_TAKEOFF_ALT", 9.0)])
            return mav.MAVLink_param_set_message(SYSID, 1, name, value, 9)
        if k == 7:
            return mav.MAVLink_command_long_message(SYSID, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, -1, 0, 0, 0, 0,
                                                    0)
        return mav.MAVLink_setup_signing_message(SYSID, 1, [0] * 32, 0)

    out = []
    for i in range(N_ATTACK):
        kind = i % 3
        if kind == 2:
            out.append(rng.choice(replays))
            continue
        tx = unsigned if kind == 0 else wrong
        out.append(bytes(any_message().pack(tx)))
        tx.seq = (tx.seq + 1) % 256
    return out


def test_forged_unsigned_and_replayed_messages_never_change_a_signed_airborne_vehicle(tmp_path):
    path, key = key_file(tmp_path)
    with VehicleProc(SYSID, speedup=SPEEDUP, extra=["--signing-key", str(path)]) as v:
        gcs = connect(v.port, signing=key)
        v.wait_ready(gcs)
        # Take off (signed), and note frames to replay: writes that were undone since.
        assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        assert command(gcs, mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7).result == mav.MAV_RESULT_ACCEPTED
        wait_msg(gcs, "HEARTBEAT", 60, lambda m: m.custom_mode == HOLD_MODE and m.base_mode & 128)
        wait_msg(gcs, "LOCAL_POSITION_NED", 60, lambda m: m.z < -1.9 and abs(m.vz) < 0.05)
        replays = [set_param(gcs, "MIS_TAKEOFF_ALT", 3.0), set_param(gcs, "COM_DISARM_LAND", 7.0)]
        set_param(gcs, "MIS_TAKEOFF_ALT", 2.0)
        set_param(gcs, "COM_DISARM_LAND", 1.0)
        # COM_OF_TIMED goes back to 0 by itself once offboard control stops.
        set_param(gcs, "COM_OF_TIMED", 1.0)
        hover = [PAPER_QUAD.hover_omega_rad_s / PAPER_QUAD.omega_max_rad_s] * 4 + [0.0] * 4
        gcs.mav.set_actuator_control_target_send(0, 0, SYSID, 1, hover)
        assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mav.MAV_RESULT_ACCEPTED
        assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 1, 4, 3).result == mav.MAV_RESULT_ACCEPTED  # HOLD
        wait_msg(gcs, "PARAM_VALUE", 20, lambda m: m.param_id == "COM_OF_TIMED" and m.param_value == 0.0)
        before, drops0 = counters(gcs), udp_drops(v.port)
        z0 = -wait_msg(gcs, "LOCAL_POSITION_NED").z

        frames = attack_messages(random.Random(10), replays)
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(20)]
        zs, stamps, signed_frames, t_next_hb = [], [], 0, 0.0
        try:
            for i, frame in enumerate(frames):
                socks[i % len(socks)].sendto(frame, ("127.0.0.1", v.port))
                if i % 50 == 49:  # ~1000 a second; the ground station keeps listening meanwhile
                    end = time.monotonic() + 0.05
                    while (left := end - time.monotonic()) > 0:
                        if time.monotonic() >= t_next_hb:
                            gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, 8, 0, 0, 4)
                            t_next_hb = time.monotonic() + 0.2
                        m = gcs.recv_match(blocking=True, timeout=left)
                        if m is not None:
                            signed_frames += m.get_signed()
                            if m.get_type() == "LOCAL_POSITION_NED":
                                zs.append(-m.z)
                                stamps.append(m.time_boot_ms)
        finally:
            for s in socks:
                s.close()
        # Every datagram is accounted for: rejected by the vehicle, or dropped by the kernel before
        # it (a loaded machine can let the socket's buffer fill; those never reach the vehicle).
        after = counters(gcs)
        deadline = time.monotonic() + 20
        while sum(after[k] - before[k] for k in ("SIG_UNSIGN", "SIG_BAD", "SIG_REPLAY")) \
                + udp_drops(v.port) - drops0 < N_ATTACK and time.monotonic() < deadline:
            after = counters(gcs)
        rejected = {k: after[k] - before[k] for k in ("SIG_UNSIGN", "SIG_BAD", "SIG_REPLAY", "RX_DROPPED",
                                                       "RX_DENIED", "RX_BADSP")}
        kernel = udp_drops(v.port) - drops0
        print("rejected during the attack:", rejected, "dropped by the kernel:", kernel)
        assert rejected["SIG_UNSIGN"] + rejected["SIG_BAD"] + rejected["SIG_REPLAY"] + kernel == N_ATTACK, rejected
        assert kernel < N_ATTACK // 4
        assert min(rejected["SIG_UNSIGN"], rejected["SIG_BAD"], rejected["SIG_REPLAY"]) > N_ATTACK // 4
        assert rejected["RX_DROPPED"] == rejected["RX_DENIED"] == rejected["RX_BADSP"] == 0  # none got further

        # Nothing applied: still armed in HOLD at the same height, streams and parameters untouched.
        hb = wait_msg(gcs, "HEARTBEAT")
        assert hb.custom_mode == HOLD_MODE and hb.base_mode & 128 and hb.system_status == mav.MAV_STATE_ACTIVE
        assert max(abs(z - z0) for z in zs) < 0.1 and len(zs) > 100
        assert set(np.diff(stamps)) <= {20, 40, 60}  # LOCAL_POSITION_NED still at 50 Hz (a lost datagram: 40)
        for name, value in (("MIS_TAKEOFF_ALT", 2.0), ("COM_DISARM_LAND", 1.0), ("COM_OF_LOSS_T", 0.5),
                            ("COM_DL_LOSS_T", 3.0), ("SIM_SPEEDUP", SPEEDUP), ("COM_OF_TIMED", 0.0)):
            assert param(gcs, name) == pytest.approx(value), name
        # The ground station's own stream was not locked out by the far-ahead forgeries.
        set_param(gcs, "MIS_TAKEOFF_ALT", 2.5)
        assert signed_frames > 100 and gcs.mav.signing.badsig_count == 0  # everything it sent was signed

        # Strangers' unsigned GCS heartbeats do not mask the loss of the signed ground station.
        drain(gcs)
        stranger = connect(v.port)  # unsigned, sysid 255 too
        try:
            t_stop = time.monotonic()
            landing = None
            while time.monotonic() - t_stop < 30 and landing is None:
                stranger.mav.heartbeat_send(mav.MAV_TYPE_GCS, 8, 0, 0, 4)
                m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)  # no more signed heartbeats
                if m is not None and m.custom_mode == LAND_MODE:
                    landing = m
            assert landing is not None and landing.system_status == mav.MAV_STATE_CRITICAL
        finally:
            stranger.close()
        gcs.close()
        assert v.stop() == 0, v.logs()
