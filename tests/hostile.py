"""Hostile Zenoh payloads for the bus tests: random bytes, truncated and mutated valid ones.

``hostile_payloads(rng, n, sysid)`` yields ``n`` payloads, a quarter each: random bytes of
random length, a valid payload cut short, a valid payload with 1-3 bytes overwritten, and a
valid payload with one bit flipped and sometimes bytes appended. The valid ones are every
kind the bus carries (states P2 and P3, telemetry, command, reply, service status), with
sender ``sysid``; a mutation may still decode (a flipped float bit is a valid float).
"""

from __future__ import annotations

import random
from collections.abc import Iterator

import numpy as np

from gcs.control.info import InfoPattern
from gcs.links.wire import (
    Failsafe,
    Role,
    Telemetry,
    WireMode,
    encode_command,
    encode_command_reply,
    encode_state_full,
    encode_state_limited,
    encode_telemetry,
)
from gcs.links.wire.command import Command, CommandReply, ReplyStatus
from gcs.links.wire.status import ServicePhase, encode_service_status, make_status

__all__ = ["valid_payloads", "hostile_payloads"]


def valid_payloads(sysid: int, t_sim_s: float = 1.0) -> list[bytes]:
    tel = Telemetry(sysid=sysid, seq=0, t_sim_s=t_sim_s, role=Role.FOLLOWER, mode=WireMode.OFFBOARD, armed=True,
                    failsafe=Failsafe.NONE, p_enu_m=(1.0, 2.0, 3.0), q_wxyz=(1.0, 0.0, 0.0, 0.0),
                    v_enu_m_s=(0.0, 0.0, 0.0), rotor_rad_s=(557.0,) * 4, error_m=0.5)
    status = make_status(ServicePhase.RUNNING, InfoPattern.FULL, 1.0, "line", 1, {2: (2.0, 0.0, 2.0)}, [(2, 1)])
    return [encode_state_full(sysid, 5, t_sim_s, np.zeros(6), np.zeros((10, 3))),
            encode_state_limited(sysid, 5, t_sim_s, np.zeros(6), np.zeros(3)),
            encode_telemetry(tel, seq=3),
            encode_command(Command.set_offset(2, (1.0, 2.0, 3.0))),
            encode_command_reply(CommandReply(ReplyStatus.ACCEPTED, None, 1, "ok")),
            encode_service_status(status, seq=0)]


def hostile_payloads(rng: random.Random, n: int, sysid: int, t_sim_s: float = 1.0) -> Iterator[bytes]:
    valid = valid_payloads(sysid, t_sim_s)
    for i in range(n):
        v = rng.choice(valid)
        how = i % 4
        if how == 0:
            yield rng.randbytes(rng.randrange(0, 400))
        elif how == 1:
            yield v[:rng.randrange(0, len(v))]
        elif how == 2:
            b = bytearray(v)
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] = rng.getrandbits(8)
            yield bytes(b)
        else:
            b = bytearray(v)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            yield bytes(b) + (rng.randbytes(rng.randrange(1, 30)) if rng.random() < 0.5 else b"")
