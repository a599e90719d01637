"""The setpoint stream's copies and keep-alives (gcs.service.setpoints) over a real UDP socket:
every datagram is the setpoint as first sent, each signed anew (a signing vehicle takes them
all, none is a replay), and only a stream older than the keep-alive age is re-sent."""

from __future__ import annotations

import socket
import time

from gcs.links.mavlink.link import LinkConfig, MavlinkLink
from gcs.service.setpoints import SETPOINT_COPIES, SetpointStream
from vehicles.mavlink_signing import SigningKey, VerifyingParser, key_from_passphrase
from vehicles.params import PAPER_QUAD

KEY = SigningKey(key_from_passphrase("keep-alive"))


def _received(sock: socket.socket, parser: VerifyingParser) -> list:
    out: list = []
    sock.settimeout(0.5)
    while True:
        try:
            data, _ = sock.recvfrom(2048)
        except TimeoutError:
            return out
        out += [m for m in parser.parse_datagram(data) if m.get_type() != "BAD_DATA"]


def test_copies_and_keep_alives_are_the_first_setpoint_signed_anew():
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    parser = VerifyingParser(KEY)
    stream = SetpointStream(PAPER_QUAD, speedup=1.0)
    with vehicle, MavlinkLink(7, vehicle.getsockname()[1], config=LinkConfig(signing=KEY)) as link:
        stream.attitude(link, [1.0, 0.0, 0.0, 0.0], 3.0, apply_at_s=12.3)
        assert stream.keep_alive({7: link}) == 0  # not old yet
        time.sleep(stream.max_age_wall_s * 1.2)
        assert stream.keep_alive({7: link}, skip={7}) == 0
        assert stream.keep_alive({7: link}) == 1
        time.sleep(stream.max_age_wall_s * 1.2)  # two ages without a new one: both copies
        assert stream.keep_alive({7: link}) == SETPOINT_COPIES
        msgs = [m for m in _received(vehicle, parser) if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(msgs) == 2 * SETPOINT_COPIES + 1
    assert all(m.get_signed() and parser.problem(m) is None for m in msgs)  # none refused as a replay
    values = {(m.time_boot_ms, round(m.thrust, 6), tuple(m.q)) for m in msgs}  # (q: the NED/FRD level)
    assert len(values) == 1 and next(iter(values))[:2] == (12300, round(3.0 / PAPER_QUAD.thrust_max_n, 6))
