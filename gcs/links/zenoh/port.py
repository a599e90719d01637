"""One agent's publishers and liveliness token on a swarm's bus (made by ``ZenohBus.declare_agent``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from gcs.control.info import InfoPattern
from gcs.links.wire import Telemetry, encode_state_full, encode_state_limited, encode_telemetry
from gcs.links.zenoh.keys import Role

if TYPE_CHECKING:
    from gcs.links.zenoh.bus import ZenohBus

__all__ = ["AgentPort"]

_U32 = 0xFFFFFFFF


class AgentPort:
    """One agent on the bus: its liveliness token and its publishers. Made by ``declare_agent``."""

    def __init__(self, bus: ZenohBus, sysid: int, role: Role) -> None:
        self.bus, self.sysid, self.role = bus, sysid, role
        s, k = bus._require_session(), bus.keys
        self._state_key, self._telem_key = k.state(sysid), k.telemetry(sysid)
        self._state_pub = s.declare_publisher(self._state_key, express=True)
        self._telem_pub = s.declare_publisher(self._telem_key)
        self._token: zenoh.LivelinessToken | None = s.liveliness().declare_token(k.alive(role, sysid))
        self._state_seq = 0
        self._telem_seq = 0
        self._closed = False

    def publish_state(self, info: InfoPattern, t_sim_s: float, x_tr, plan_tr_m_s2) -> int:
        """Send x_tr(k-1) and, by ``info``, the whole plan (P2) or its first row (P3).
        Returns the payload size in bytes. Bad input raises ValueError and sends nothing."""
        self._check_open()
        seq = self._state_seq
        if InfoPattern(info) is InfoPattern.FULL:
            buf = encode_state_full(self.sysid, seq, t_sim_s, x_tr, plan_tr_m_s2)
        else:
            plan = np.asarray(plan_tr_m_s2, dtype=float)
            first = plan[0] if plan.ndim == 2 else plan
            buf = encode_state_limited(self.sysid, seq, t_sim_s, x_tr, first)
        self._state_pub.put(buf)
        self._state_seq = (seq + 1) & _U32
        self.bus._count_tx(self._state_key, len(buf))
        return len(buf)

    def publish_telemetry(self, msg: Telemetry) -> int:
        """Send ``msg`` (its sysid must be this agent's; the port numbers it)."""
        self._check_open()
        if msg.sysid != self.sysid:
            raise ValueError(f"telemetry of sysid {msg.sysid} on the port of sysid {self.sysid}")
        buf = encode_telemetry(msg, seq=self._telem_seq)
        self._telem_pub.put(buf)
        self._telem_seq = (self._telem_seq + 1) & _U32
        self.bus._count_tx(self._telem_key, len(buf))
        return len(buf)

    def telemetry_wanted(self) -> bool:
        """Someone subscribes to this agent's telemetry (a viewer): else there is no need to
        build it. True when Zenoh cannot tell."""
        try:
            status: Any = self._telem_pub.matching_status  # (the stubs call it a bool)
            return bool(status.matching)
        except zenoh.ZError:
            return True

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"agent port {self.sysid} is closed")

    def withdraw(self) -> None:
        """Undeclare the liveliness token only: the agent shows as gone (others re-target its
        orphans) while its vehicle's telemetry may still be published. Idempotent."""
        if self._token is None:
            return
        token, self._token = self._token, None
        try:
            token.undeclare()
        except zenoh.ZError:  # the session is already closed
            pass

    def close(self) -> None:
        """Undeclare the token (the agent shows as gone) and the publishers."""
        if self._closed:
            return
        self._closed = True
        for obj in (self._token, self._state_pub, self._telem_pub):
            if obj is None:
                continue
            try:
                obj.undeclare()
            except zenoh.ZError:  # the session is already closed
                pass
