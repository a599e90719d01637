"""Settings, answers and named errors of ``gcs.links.mavlink_link`` (kept apart so the link
module is about sockets, threads and the command protocol)."""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav  # noqa: E402

__all__ = [
    "LinkConfig", "CommandAck", "LinkError", "LinkTimeout", "LinkLost", "LinkClosed", "CommandRejected",
    "CommandTimeout", "is_real", "enum_name", "text_of",
]


def is_real(x: object) -> bool:
    """A finite real number (numpy scalars included, bool excluded)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(float(x))


class LinkError(Exception):
    """Base of every error of the MAVLink link."""


class LinkTimeout(LinkError, TimeoutError):
    """A wait (connection, telemetry) ran out of time."""


class LinkLost(LinkError):
    """The vehicle was connected and has fallen silent (see ``LinkConfig.lost_after_s``)."""


class LinkClosed(LinkError):
    """The link was closed while (or before) something waited on it."""


class CommandRejected(LinkError):
    """The vehicle answered a command with a final result other than ACCEPTED."""

    def __init__(self, command: int, result: int) -> None:
        self.command, self.result = int(command), int(result)
        super().__init__(f"{enum_name('MAV_CMD', command)} rejected: {enum_name('MAV_RESULT', result)}")


class CommandTimeout(LinkError, TimeoutError):
    """No final COMMAND_ACK after every try."""

    def __init__(self, command: int, attempts: int) -> None:
        self.command, self.attempts = int(command), int(attempts)
        super().__init__(f"{enum_name('MAV_CMD', command)}: no COMMAND_ACK after {attempts} tries")


def text_of(raw: bytes | str) -> str:
    return (raw.decode("utf-8", "replace") if isinstance(raw, (bytes, bytearray)) else str(raw)).rstrip("\x00")


def enum_name(enum: str, value: int) -> str:
    entry = mav.enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else f"{enum}({value})"


@dataclass(frozen=True)
class LinkConfig:
    """Who we are on the link and how patient we are (wall seconds)."""

    own_sysid: int = 255
    own_compid: int = mav.MAV_COMP_ID_MISSIONPLANNER
    vehicle_compid: int = 1
    # Our HEARTBEAT every this many of the VEHICLE's simulated seconds (its GCS-lost failsafe
    # counts sim time, so at a speed-up of 4 we send at 4 Hz wall), with the measured rate.
    heartbeat_period_sim_s: float = 1.0
    timesync_period_s: float = 1.0
    # Lost after this many wall seconds without its HEARTBEAT, and at least 2.5 of its
    # (1 Hz sim) heartbeat periods, so a slower-than-real-time swarm is not called lost.
    lost_after_s: float = 2.0
    command_timeout_s: float = 0.5
    command_tries: int = 3
    in_progress_timeout_s: float = 5.0
    timesync_window: int = 8
    sim_rate_hint: float = 1.0  # the vehicles' speed-up, used until TIMESYNC has fitted it

    def __post_init__(self) -> None:
        for name in ("own_sysid", "own_compid", "vehicle_compid"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ValueError(f"LinkConfig.{name} must be an integer in 1..255, got {v!r}")
        for name in ("heartbeat_period_sim_s", "timesync_period_s", "lost_after_s", "command_timeout_s",
                     "in_progress_timeout_s", "sim_rate_hint"):
            v = getattr(self, name)
            if not is_real(v) or v <= 0.0:
                raise ValueError(f"LinkConfig.{name} must be a finite number > 0, got {v!r}")
        if not isinstance(self.command_tries, int) or self.command_tries < 1:
            raise ValueError(f"LinkConfig.command_tries must be an integer >= 1, got {self.command_tries!r}")
        if not isinstance(self.timesync_window, int) or self.timesync_window < 1:
            raise ValueError(f"LinkConfig.timesync_window must be an integer >= 1, got {self.timesync_window!r}")


@dataclass(frozen=True)
class CommandAck:
    """A command's final, accepted answer and what it took to get it."""

    command: int
    result: int
    attempts: int  # COMMAND_LONGs sent (1 = no retry)
    elapsed_s: float  # wall time from the first send to the final ACK
