"""Settings, answers and named errors of ``gcs.links.mavlink.link`` (kept apart so the link
module is about sockets, threads and the command protocol)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from vehicles.checks import check_numbers, is_real
from vehicles.mavlink_signing import SigningKey

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

__all__ = [
    "LinkConfig", "CommandAck", "LinkError", "LinkTimeout", "LinkLost", "LinkClosed", "CommandRejected",
    "CommandTimeout", "is_real", "enum_name", "text_of", "TextChunks",
]


class LinkError(Exception):
    """Base of every error of the MAVLink link."""


class LinkTimeout(LinkError, TimeoutError):
    """A wait (connection, telemetry) ran out of time."""


class LinkLost(LinkError):
    """The vehicle was connected and nothing of it arrived for ``LinkConfig.lost_after_s``."""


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


class TextChunks:
    """STATUSTEXTs put together: MAVLink 2 sends a text longer than 50 characters as chunks
    of one ``id`` (``chunk_seq`` 0, 1, ...), the first shorter than 50 ending it. A lost chunk
    reads "[...]"; at most ``MAX_PENDING`` texts wait for their end (the oldest goes)."""

    MAX_PENDING = 8

    def __init__(self) -> None:
        self._pending: dict[int, dict[int, str]] = {}

    def add(self, msg: Any) -> str | None:
        """The whole text once ``msg`` (a STATUSTEXT) completes one; None while it waits."""
        text = text_of(msg.text)
        tid = int(getattr(msg, "id", 0) or 0)
        if tid == 0:
            return text
        parts = self._pending.setdefault(tid, {})
        parts[int(getattr(msg, "chunk_seq", 0) or 0)] = text
        if len(text) >= 50:
            if len(self._pending) > self.MAX_PENDING:
                self._pending.pop(next(iter(self._pending)))
            return None
        del self._pending[tid]
        return "".join(parts.get(k, "[...]") for k in range(max(parts) + 1))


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
    # Lost after this many wall seconds in which nothing at all arrived from it (a time window
    # on every stream, ~180 frames a second, not a count of 1 Hz heartbeats: lost datagrams do
    # not add up to a lost vehicle), and at least 2.5 simulated seconds, so a
    # slower-than-real-time swarm is not called lost.
    lost_after_s: float = 2.0
    command_timeout_s: float = 0.5
    command_tries: int = 3
    in_progress_timeout_s: float = 5.0
    timesync_window: int = 8
    sim_rate_hint: float = 1.0  # the vehicles' speed-up, used until TIMESYNC has fitted it
    # With a hub (a swarm clock), also: the swarm's clock ran this far past the vehicle's, or
    # the silence lasted this long in wall time (gcs.links.mavlink.liveness).
    lost_after_sim_s: float = 5.0
    frozen_lost_after_s: float = 10.0
    # MAVLink 2 signing: every frame sent is signed, and only the vehicle's validly signed
    # frames are taken (None: open; docs/mavlink.md, "Signing").
    signing: SigningKey | None = None

    def __post_init__(self) -> None:
        check_numbers(self, "own_sysid", "own_compid", "vehicle_compid", integer=True, at_least=1, at_most=255)
        check_numbers(self, "heartbeat_period_sim_s", "timesync_period_s", "lost_after_s", "command_timeout_s",
                      "in_progress_timeout_s", "sim_rate_hint", "lost_after_sim_s", "frozen_lost_after_s",
                      above=0.0)
        check_numbers(self, "command_tries", "timesync_window", integer=True, at_least=1)
        if self.signing is not None and not isinstance(self.signing, SigningKey):
            raise ValueError("LinkConfig.signing must be a SigningKey or None")


@dataclass(frozen=True)
class CommandAck:
    """A command's final, accepted answer and what it took to get it."""

    command: int
    result: int
    attempts: int  # COMMAND_LONGs sent (1 = no retry)
    elapsed_s: float  # wall time from the first send to the final ACK
