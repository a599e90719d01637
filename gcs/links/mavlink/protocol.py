"""MAVLink's request protocols, as the link speaks them: COMMAND_LONG until its final
COMMAND_ACK (resent with ``confirmation`` + 1, IN_PROGRESS extends the wait) and PARAM_SET
until the vehicle's PARAM_VALUE. Every wait gives up with ``LinkLost`` once a connected
vehicle falls silent."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav

from gcs.links.mavlink.types import (
    CommandAck,
    CommandRejected,
    CommandTimeout,
    LinkConfig,
    LinkError,
    LinkTimeout,
    enum_name,
    is_real,
)

__all__ = ["ParamRejected", "RequestProtocol"]

log = logging.getLogger(__name__)


class ParamRejected(LinkError):
    """The vehicle answered a PARAM_SET with a value other than the one asked for (it refused)."""


class RequestProtocol:
    """Commands and parameter sets of :class:`~gcs.links.mavlink.link.MavlinkLink` (its base)."""

    sysid: int
    config: LinkConfig
    command_retries: int
    _tx: Any
    _cond: threading.Condition
    _replies: threading.Condition  # on _cond's lock: notified by COMMAND_ACK, PARAM_VALUE, loss and close
    _acks: dict[int, Any]
    _param_values: dict[str, Any]
    _param_lock: threading.Lock
    _cmd_locks: dict[int, threading.Lock]

    def _send(self, msg: Any) -> None:
        raise NotImplementedError

    def _check_usable(self, lost_raises: bool) -> None:
        raise NotImplementedError

    def command_long(self, command: int, params: Sequence[float] | np.ndarray = (), *,
                     timeout_s: float | None = None, tries: int | None = None) -> CommandAck:
        """Send COMMAND_LONG and wait for its final ACK, resending on timeout.

        Raises CommandRejected on a final result other than ACCEPTED, CommandTimeout after
        ``tries`` unanswered sends, LinkLost if the vehicle falls silent meanwhile.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        timeout_s, tries = self._retry_policy(timeout_s, tries)
        with self._cond:
            lock = self._cmd_locks.setdefault(command, threading.Lock())
        with lock:  # MAVLink allows one outstanding command per id and target
            with self._cond:
                self._check_usable(lost_raises=True)
                self._acks.pop(command, None)
            t0 = time.monotonic()
            attempts = 0
            while attempts < tries:
                if attempts:
                    self.command_retries += 1
                    log.info("vehicle %d: %s unanswered, retry %d", self.sysid,
                             enum_name("MAV_CMD", command), attempts)
                self._send(self._tx.command_long_encode(self.sysid, self.config.vehicle_compid, command,
                                                        min(attempts, 255), *p))
                attempts += 1
                ack = self._await_ack(command, timeout_s)
                if ack is None:
                    continue
                if ack.result == mav.MAV_RESULT_ACCEPTED:
                    return CommandAck(command, ack.result, attempts, time.monotonic() - t0)
                raise CommandRejected(command, ack.result)
            raise CommandTimeout(command, attempts)

    def _await_ack(self, command: int, timeout_s: float) -> mav.MAVLink_command_ack_message | None:
        """The final ACK of ``command`` within timeout_s (IN_PROGRESS extends it), or None."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                ack = self._acks.pop(command, None)
                if ack is not None:
                    if ack.result != mav.MAV_RESULT_IN_PROGRESS:
                        return ack
                    deadline = time.monotonic() + self.config.in_progress_timeout_s
                self._check_usable(lost_raises=True)
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    return None
                self._replies.wait(remaining)

    def set_param(self, name: str, value: float, timeout_s: float | None = None,
                  tries: int | None = None) -> float:
        """PARAM_SET ``name`` = ``value`` and wait for the vehicle's PARAM_VALUE of it, resending
        on timeout like commands. Returns the value the vehicle reports; raises ParamRejected if
        it reports another one (it refused and says why in a STATUSTEXT), LinkTimeout after
        ``tries`` unanswered sends, LinkLost if the vehicle falls silent meanwhile."""
        if not isinstance(name, str) or not 1 <= len(name) <= 16 or not name.isascii():
            raise ValueError(f"parameter name must be 1..16 ASCII characters, got {name!r}")
        if not is_real(value) or not math.isfinite(value):
            raise ValueError(f"parameter {name} needs a finite number, got {value!r}")
        timeout_s, tries = self._retry_policy(timeout_s, tries)
        wanted = float(np.float32(value))  # REAL32 on the wire
        with self._param_lock:
            for attempt in range(tries):
                with self._cond:
                    self._check_usable(lost_raises=True)
                    self._param_values.pop(name, None)
                if attempt:
                    self.command_retries += 1
                    log.info("vehicle %d: PARAM_SET %s unanswered, retry %d", self.sysid, name, attempt)
                self._send(self._tx.param_set_encode(self.sysid, self.config.vehicle_compid, name.encode(),
                                                     wanted, mav.MAV_PARAM_TYPE_REAL32))
                deadline = time.monotonic() + timeout_s
                with self._cond:
                    while name not in self._param_values:
                        self._check_usable(lost_raises=True)
                        remaining = deadline - time.monotonic()
                        if remaining <= 0.0:
                            break
                        self._replies.wait(remaining)
                    got = self._param_values.get(name)
                if got is None:
                    continue
                if float(np.float32(got.param_value)) != wanted:
                    raise ParamRejected(f"vehicle {self.sysid} kept {name} = {got.param_value:g} "
                                        f"(asked for {value:g})")
                return float(got.param_value)
            raise LinkTimeout(f"vehicle {self.sysid}: no PARAM_VALUE for {name} after {tries} PARAM_SETs")

    def _retry_policy(self, timeout_s: float | None, tries: int | None) -> tuple[float, int]:
        """A request's (timeout per try, tries): the given ones, else the link's config."""
        timeout_s = self.config.command_timeout_s if timeout_s is None else timeout_s
        tries = self.config.command_tries if tries is None else tries
        if not is_real(timeout_s) or timeout_s <= 0.0 or isinstance(tries, bool) or not isinstance(tries, int) \
                or tries < 1:
            raise ValueError(f"need timeout_s > 0 and tries >= 1, got {timeout_s!r}, {tries!r}")
        return float(timeout_s), tries
