"""Which telemetry streams the service asks its vehicles for, and how often.

A vehicle streams ~144 messages/s by default (50 Hz position and attitude quaternion, the
rest for a ground station's displays: vehicles/endpoint.py ``DEFAULT_INTERVALS_S``), and the
service parses every one of them in one Python process: about 1 % of a core per vehicle, so
a hundred vehicles and their hosts do not fit on two cores. A big swarm (more than
``LEAN_FROM_VEHICLES`` vehicles flown here, or ``streams="lean"``) is therefore asked, once
connected, with SET_MESSAGE_INTERVAL for only what the service reads, at lean rates:
position and attitude quaternion every :func:`lean_period_s` (the shortest multiple of the
default 20 ms period of at least ``LEAN_MIN_PERIOD_S`` that divides the control period T, so
that every t_k and every lead D stays on the vehicles' telemetry grid: 60 ms for T = 0.3 s),
the redundant streams (ATTITUDE, SYSTEM_TIME) off and the display ones slower. The lead and
the step grid follow the period (:class:`gcs.service.timing.StepTiming`).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

from gcs.links.mavlink.link import MavlinkLink
from gcs.service.config import STREAM_CHOICES
from gcs.service.fanout import each_link
from gcs.service.timing import TELEMETRY_PERIOD_S

__all__ = ["CONNECT_BATCH", "LEAN_FROM_VEHICLES", "LEAN_MIN_PERIOD_S", "STREAM_CHOICES", "lean", "lean_period_s",
           "lean_rates_hz",
           "request_lean"]

log = logging.getLogger(__name__)

LEAN_FROM_VEHICLES = 25  # "auto": lean above this many vehicles flown by one service
LEAN_MIN_PERIOD_S = 0.04  # position/attitude no more often than 25 Hz when lean
LEAN_TRIES = 5  # SET_MESSAGE_INTERVAL tries per stream and vehicle (a starved host answers late)
CONNECT_BATCH = 10  # a lean swarm is connected this many vehicles at a time, each batch made lean first

# Hz of the other streams when lean (0: off); HEARTBEAT, HOME_POSITION, SYS_STATUS stay as they are.
_LEAN_OTHERS_HZ = {
    mav.MAVLINK_MSG_ID_ATTITUDE: 0.0,  # repeats ATTITUDE_QUATERNION
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: 0.0,  # never read
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0,  # home's altitude before HOME_POSITION
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,  # the landed state
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 5.0,  # rotors: run.csv, viewers
    mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 1.0,  # P4_MS
    mav.MAVLINK_MSG_ID_NAMED_VALUE_INT: 0.5,  # the vehicle's counters
}


def lean(choice: str, n_vehicles: int) -> bool:
    """Whether a service flying ``n_vehicles`` asks for lean streams (``choice``: STREAM_CHOICES)."""
    if choice not in STREAM_CHOICES:
        raise ValueError(f"streams must be one of {STREAM_CHOICES}, got {choice!r}")
    return choice == "lean" or (choice == "auto" and n_vehicles > LEAN_FROM_VEHICLES)


def lean_period_s(sample_s: float) -> float:
    """The lean position/attitude period for control period ``sample_s``: the shortest
    multiple of the 20 ms default of at least LEAN_MIN_PERIOD_S dividing it (else 20 ms)."""
    n_min = int(math.ceil(LEAN_MIN_PERIOD_S / TELEMETRY_PERIOD_S - 1e-9))
    for n in range(n_min, int(sample_s / TELEMETRY_PERIOD_S + 1e-9) + 1):
        q = sample_s / (n * TELEMETRY_PERIOD_S)
        if abs(q - round(q)) < 1e-6:
            return round(n * TELEMETRY_PERIOD_S, 9)
    return TELEMETRY_PERIOD_S


def lean_rates_hz(period_s: float) -> dict[int, float]:
    """Message id -> rate (Hz, 0 off) a lean swarm is asked for."""
    hot = 1.0 / period_s
    return {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: hot, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: hot,
            **_LEAN_OTHERS_HZ}


def request_lean(links: Mapping[int, MavlinkLink], period_s: float, deadline_s: float) -> dict[int, str]:
    """Ask every vehicle for the lean streams (all vehicles at once, within ``deadline_s``);
    sysid -> error of each that did not take them all (it streams the defaults, which the
    service reads as well: it only costs more)."""
    rates = lean_rates_hz(period_s)

    def ask(_s: int, link: MavlinkLink) -> None:
        for msg_id, hz in rates.items():
            link.set_message_interval(msg_id, hz, tries=LEAN_TRIES)

    failed = each_link(links, ask, deadline_s, "lean streams")
    log.debug("lean streams asked of vehicle(s) %s%s", sorted(links), f"; {sorted(failed)} kept the defaults"
              if failed else "")
    return failed
