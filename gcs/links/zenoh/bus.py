"""The formation service's Zenoh bus: sessions, neighbour state, telemetry, commands, liveliness.

One ``ZenohBus`` is one Zenoh session; it hosts one agent (``declare_agent``) or many, and
keeps a "latest value wins" table per sender for what it subscribes to. Zenoh runs the
callbacks on its own threads: they decode, take one lock, update a table and return. Why
commands and the service status are queryables: docs/zenoh.md.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import zenoh

from gcs.links.wire import (
    DecodeError,
    Kind,
    RejectReason,
    StateFull,
    StateLimited,
    Telemetry,
    decode,
)
from gcs.links.wire.command import (
    Command,
    CommandReply,
    ReplyStatus,
    encode_command,
    encode_command_reply,
)
from gcs.links.wire.status import ServiceStatus, encode_service_status
from gcs.links.zenoh.config import BusConfig, SessionMode, to_zenoh_config
from gcs.links.zenoh.keys import Role, SwarmKeys, parse_agent_key, parse_alive_key
from gcs.links.zenoh.latest import STAMP_AHEAD_LIMIT_S, Verdict, judge
from gcs.links.zenoh.port import AgentPort

__all__ = ["SessionMode", "BusConfig", "to_zenoh_config", "ZenohBus", "AgentPort",
           "KeyCounters", "CommandTimeout", "poll_until", "StateMsg"]

log = logging.getLogger(__name__)

_STATE_KINDS = frozenset({Kind.STATE_LIMITED, Kind.STATE_FULL})
_TELEM_KINDS = frozenset({Kind.TELEMETRY})
_CMD_KINDS = frozenset({Kind.COMMAND})
_REPLY_KINDS = frozenset({Kind.COMMAND_REPLY})
_STATUS_KINDS = frozenset({Kind.SERVICE_STATUS})
_U32 = 0xFFFFFFFF


@dataclass(frozen=True, slots=True)
class KeyCounters:
    """Traffic on one key expression, as seen by this session."""

    messages: int = 0
    bytes: int = 0
    rejected: int = 0  # payloads that failed to decode (received side only)
    stale: int = 0  # decoded but not newer than what the table holds
    ahead: int = 0  # decoded but stamped too far ahead of the receiver's clock (dropped)


class CommandTimeout(TimeoutError):
    """No service answered a command within the timeout."""


def poll_until(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.01) -> bool:
    """Readiness by observation: True as soon as ``predicate()`` holds, False at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


StateMsg = StateLimited | StateFull


class ZenohBus:
    """One Zenoh session of a swarm. Use as a context manager, or ``open()`` / ``close()``.

    ``node_id`` is the sender id of the commands and replies this bus sends (0 = the
    service / an anonymous viewer). ``clock``: the swarm's sim time now as this receiver
    knows it (None while unknown), which stamps may not lead by more than ``stamp_limit_s``
    (docs/zenoh.md, "Receiving rules"); without one, messages are ordered by stamp and seq only.
    """

    def __init__(self, config: BusConfig, *, node_id: int = 0, clock: Callable[[], float | None] | None = None,
                 stamp_limit_s: float = STAMP_AHEAD_LIMIT_S) -> None:
        if not isinstance(config, BusConfig):
            raise ValueError(f"config must be a BusConfig, got {type(config).__name__}")
        if not stamp_limit_s > 0:
            raise ValueError(f"stamp_limit_s must be > 0, got {stamp_limit_s!r}")
        self.config = config
        self.keys = SwarmKeys(config.swarm)
        self.node_id = node_id
        self._clock = clock
        self._stamp_limit_s = float(stamp_limit_s)
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self._decls: list = []
        self._ports: list[AgentPort] = []
        self._tx: dict[str, KeyCounters] = {}
        self._rx: dict[str, KeyCounters] = {}
        self._reasons: Counter[RejectReason] = Counter()
        self._states: dict[int, StateMsg] = {}
        self._telemetry: dict[int, Telemetry] = {}
        self._alive: set[tuple[Role, int]] = set()
        self._cmd_seq = 0
        self._warned: set[str] = set()
        self._status: ServiceStatus | None = None  # the latest received
        self._status_buf: bytes | None = None  # the latest this session put (its queryable's answer)
        self._status_pub: zenoh.Publisher | None = None
        self._status_seq = 0
        self._on_status: Callable[[ServiceStatus], None] | None = None

    # ------------------------------------------------------------ session
    def open(self) -> ZenohBus:
        if self._session is None:
            self._session = zenoh.open(to_zenoh_config(self.config))
            log.info("zenoh session %s open: listen=%s connect=%s", self._session.zid(),
                     self.config.listen, self.config.connect)
        return self

    def close(self) -> None:
        """Undeclare everything and close the session (its tokens vanish for the others)."""
        s, self._session = self._session, None
        if s is None:
            return
        for port in self._ports:
            port.close()
        for d in self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._ports.clear()
        self._decls.clear()
        s.close()

    def __enter__(self) -> ZenohBus:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the bus is not open")
        return self._session

    @property
    def session(self) -> zenoh.Session:
        return self._require_session()

    # ------------------------------------------------------------ agents and presence
    def declare_agent(self, sysid: int, role: Role) -> AgentPort:
        """Publishers and liveliness token of one agent (leader = sysid 1, followers >= 2)."""
        role = Role(role)
        if role not in (Role.LEADER, Role.FOLLOWER):
            raise ValueError(f"an agent is LEADER or FOLLOWER, got {role.name}")
        ok = sysid == 1 if role is Role.LEADER else isinstance(sysid, int) and 2 <= sysid <= 255
        if isinstance(sysid, bool) or not ok:
            raise ValueError(f"{role.name} cannot have sysid {sysid!r} (leader 1, followers 2..255)")
        port = AgentPort(self, sysid, role)
        self._ports.append(port)
        return port

    def declare_presence(self, role: Role, node_id: int):
        """A liveliness token for a service or viewer; returns it (``undeclare()`` to leave)."""
        token = self._require_session().liveliness().declare_token(self.keys.alive(role, node_id))
        self._decls.append(token)
        return token

    # ------------------------------------------------------------ counters
    def _count_tx(self, key: str, n: int) -> None:
        with self._lock:
            c = self._tx.get(key, KeyCounters())
            self._tx[key] = dataclasses.replace(c, messages=c.messages + 1, bytes=c.bytes + n)

    def _count_rx(self, key: str, n: int, *, rejected: bool = False, stale: bool = False,
                  ahead: bool = False) -> None:
        # caller holds the lock
        c = self._rx.get(key, KeyCounters())
        self._rx[key] = KeyCounters(c.messages + 1, c.bytes + n, c.rejected + rejected,
                                    c.stale + stale, c.ahead + ahead)

    def tx_counters(self) -> dict[str, KeyCounters]:
        with self._lock:
            return dict(self._tx)

    def rx_counters(self) -> dict[str, KeyCounters]:
        with self._lock:
            return dict(self._rx)

    def rejections_by_reason(self) -> dict[RejectReason, int]:
        with self._lock:
            return dict(self._reasons)

    def rx_summary(self) -> dict[str, object]:
        """What this session dropped, over every key (for metrics.json): undecodable payloads
        by reason, stale ones, ones stamped too far ahead."""
        with self._lock:
            rx = list(self._rx.values())
            return {"received": sum(c.messages for c in rx),
                    "rejected": {r.name.lower(): n for r, n in sorted(self._reasons.items())},
                    "stale": sum(c.stale for c in rx), "ahead": sum(c.ahead for c in rx)}

    def _anchor_s(self) -> float | None:
        """The sim time a stamp may not lead by more than the limit; None: no bound."""
        if self._clock is None:
            return None
        try:
            return self._clock()
        except (RuntimeError, ValueError):  # e.g. a link closing under us: no bound this once
            return None

    def _accept(self, key: str, n: int, held, msg) -> bool:
        """Judge ``msg`` against ``held`` (caller holds the lock), count it; True to take it."""
        v = judge(held, msg.t_sim_s, msg.seq, self._anchor_s(), self._stamp_limit_s)
        self._count_rx(key, n, stale=v is Verdict.STALE, ahead=v is Verdict.AHEAD)
        if v is Verdict.AHEAD:
            first = key + "#ahead" not in self._warned
            self._warned.add(key + "#ahead")
            (log.warning if first else log.debug)("dropped a payload on %s stamped %.6g s, more than %.2f s ahead "
                                                  "of this receiver's clock", key, msg.t_sim_s, self._stamp_limit_s)
            return False
        return v is Verdict.NEWER

    def state_bytes_sent(self, sysid: int) -> int:
        """Neighbour-state bytes this session sent for ``sysid`` (for neighbour_bytes_per_s)."""
        with self._lock:
            return self._tx.get(self.keys.state(sysid), KeyCounters()).bytes

    def _reject(self, key: str, n: int, err: DecodeError) -> None:
        with self._lock:
            self._count_rx(key, n, rejected=True)
            self._reasons[err.reason] += 1
            first = key not in self._warned
            self._warned.add(key)
        (log.warning if first else log.debug)("rejected payload on %s: %s", key, err)

    # ------------------------------------------------------------ neighbour state
    def subscribe_states(self, sysids: Iterable[int] | None = None,
                         on_state: Callable[[StateMsg], None] | None = None) -> None:
        """Keep the latest state of each of ``sysids`` (None: every agent of the swarm).
        ``on_state`` runs on a zenoh thread for each accepted (newer) message."""
        s = self._require_session()
        keys = [self.keys.all_states] if sysids is None else [self.keys.state(i) for i in sysids]
        for k in keys:
            self._decls.append(s.declare_subscriber(
                k, lambda sample: self._on_sample(sample, _STATE_KINDS, self._states, on_state)))

    def latest_state(self, sysid: int) -> StateMsg | None:
        with self._lock:
            return self._states.get(sysid)

    def latest_states(self) -> dict[int, StateMsg]:
        with self._lock:
            return dict(self._states)

    def forget(self, sysid: int) -> None:
        """Drop what the tables hold of ``sysid`` (a restarted agent numbers from 0 again)."""
        with self._lock:
            self._states.pop(sysid, None)
            self._telemetry.pop(sysid, None)

    # ------------------------------------------------------------ telemetry
    def subscribe_telemetry(self, on_telemetry: Callable[[Telemetry], None] | None = None) -> None:
        s = self._require_session()
        self._decls.append(s.declare_subscriber(
            self.keys.all_telemetry,
            lambda sample: self._on_sample(sample, _TELEM_KINDS, self._telemetry, on_telemetry)))

    def latest_telemetry(self) -> dict[int, Telemetry]:
        with self._lock:
            return dict(self._telemetry)

    def _on_sample(self, sample: zenoh.Sample, kinds, table: dict, callback) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        buf = sample.payload.to_bytes()
        parsed = parse_agent_key(self.keys, key)
        if parsed is None:
            self._reject(key, len(buf), DecodeError(RejectReason.SYSID_MISMATCH, "key has no sysid"))
            return
        try:
            msg = decode(buf, kinds=kinds, sysid=parsed[0])
        except DecodeError as e:
            self._reject(key, len(buf), e)
            return
        with self._lock:
            newer = self._accept(key, len(buf), table.get(msg.sysid), msg)
            if newer:
                table[msg.sysid] = msg
        if newer and callback is not None:
            callback(msg)

    # ------------------------------------------------------------ liveliness
    def watch_alive(self, on_change: Callable[[Role, int, bool], None] | None = None) -> None:
        """Track the swarm's liveliness tokens (those already present too). A token that goes
        away also clears that sysid's tables, so its next seq 0 is accepted."""
        s = self._require_session()
        self._decls.append(s.liveliness().declare_subscriber(
            self.keys.all_alive, lambda sample: self._on_alive(sample, on_change), history=True))

    def _on_alive(self, sample: zenoh.Sample, on_change) -> None:
        parsed = parse_alive_key(self.keys, str(sample.key_expr))
        if parsed is None:
            log.debug("ignoring liveliness token %s", sample.key_expr)
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            (self._alive.add if up else self._alive.discard)(parsed)
            if not up and parsed[0] in (Role.LEADER, Role.FOLLOWER):
                self._states.pop(parsed[1], None)
                self._telemetry.pop(parsed[1], None)
            if not up and parsed[0] is Role.SERVICE:  # a restarted service numbers from 0
                self._status = None
        log.info("%s %d is %s", parsed[0].name.lower(), parsed[1], "alive" if up else "gone")
        if on_change is not None:
            on_change(parsed[0], parsed[1], up)

    def alive(self) -> frozenset[tuple[Role, int]]:
        """(role, id) of every token seen alive (needs ``watch_alive``)."""
        with self._lock:
            return frozenset(self._alive)

    def query_alive(self, timeout_s: float = 1.0) -> frozenset[tuple[Role, int]]:
        """Ask the network now (no subscription needed)."""
        found = set()
        for reply in self._require_session().liveliness().get(self.keys.all_alive, timeout=timeout_s):
            if reply.ok is not None and (p := parse_alive_key(self.keys, str(reply.ok.key_expr))):
                found.add(p)
        return frozenset(found)

    # ------------------------------------------------------------ service status
    def publish_service_status(self, msg: ServiceStatus) -> int:
        """Put ``msg`` (numbered by this bus) and keep it as the answer of the status
        queryable, declared on the first call. Returns the payload size in bytes."""
        s = self._require_session()
        if not isinstance(msg, ServiceStatus):
            raise ValueError(f"msg must be a ServiceStatus, got {type(msg).__name__}")
        key = self.keys.service_status
        with self._lock:
            buf = encode_service_status(msg, seq=self._status_seq)
            self._status_seq = (self._status_seq + 1) & _U32
            self._status_buf = buf
            first = self._status_pub is None
            if first:
                self._status_pub = s.declare_publisher(key)
                self._decls.append(self._status_pub)
        if first:
            self._decls.append(s.declare_queryable(key, self._on_status_query))
        assert self._status_pub is not None
        self._status_pub.put(buf)
        self._count_tx(key, len(buf))
        return len(buf)

    def _on_status_query(self, query: zenoh.Query) -> None:
        with query:
            with self._lock:
                buf = self._status_buf
            if buf is not None:
                query.reply(self.keys.service_status, buf)
                self._count_tx(self.keys.service_status, len(buf))

    def subscribe_service_status(self, on_status: Callable[[ServiceStatus], None] | None = None,
                                 query_timeout_s: float = 2.0) -> None:
        """Keep the latest service status; subscribe, then ask the service's queryable once
        (without waiting: its answer arrives on a zenoh thread like a put would)."""
        s = self._require_session()
        key = self.keys.service_status
        self._on_status = on_status
        self._decls.append(s.declare_subscriber(
            key, lambda sample: self._take_status(sample.payload.to_bytes())
            if sample.kind == zenoh.SampleKind.PUT else None))
        s.get(key, self._on_status_reply, timeout=query_timeout_s)

    def _on_status_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._take_status(reply.ok.payload.to_bytes())

    def _take_status(self, buf: bytes) -> None:
        key = self.keys.service_status
        try:
            msg = decode(buf, kinds=_STATUS_KINDS, sysid=0)
            assert isinstance(msg, ServiceStatus)  # the only kind allowed
        except DecodeError as e:
            self._reject(key, len(buf), e)
            return
        with self._lock:
            newer = self._accept(key, len(buf), self._status, msg)
            if newer:
                self._status = msg
        if newer and self._on_status is not None:
            self._on_status(msg)

    def latest_service_status(self) -> ServiceStatus | None:
        """The newest status heard (needs ``subscribe_service_status``); None before any."""
        with self._lock:
            return self._status

    # ------------------------------------------------------------ commands
    def serve_commands(self, handler: Callable[[Command], tuple[ReplyStatus, str]]) -> None:
        """Answer every command with ``handler``'s (status, message). It runs on a zenoh
        thread: validate and enqueue, do not fly there. Undecodable commands are refused.
        Declare the service's presence token *after* this: declarations reach a peer in
        order, so a viewer that sees the service alive can also reach its queryable."""
        s = self._require_session()
        self._decls.append(s.declare_queryable(self.keys.cmd, lambda q: self._on_query(q, handler)))

    def _on_query(self, query: zenoh.Query, handler) -> None:
        with query:  # dropping the query finalises it, so the querier stops waiting at once
            self._answer(query, handler)

    def _answer(self, query: zenoh.Query, handler) -> None:
        key = self.keys.cmd
        buf = query.payload.to_bytes() if query.payload is not None else b""
        code, in_reply_to = None, 0
        try:
            cmd = decode(buf, kinds=_CMD_KINDS)
            assert isinstance(cmd, Command)  # the only kind allowed
            code, in_reply_to = cmd.code, cmd.seq
            with self._lock:
                self._count_rx(key, len(buf))
            try:
                status, message = handler(cmd)
            except Exception as e:  # a handler bug must still answer the viewer
                log.exception("command handler failed on %s", cmd)
                status, message = ReplyStatus.REFUSED, f"internal error: {e}"
        except DecodeError as e:
            self._reject(key, len(buf), e)
            status, message = ReplyStatus.REFUSED, f"cannot decode command: {e}"
        with self._lock:
            seq, self._cmd_seq = self._cmd_seq, (self._cmd_seq + 1) & _U32
        reply = encode_command_reply(CommandReply(status, code, in_reply_to, message[:512],
                                                  sysid=self.node_id, seq=seq))
        query.reply(key, reply)
        self._count_tx(key, len(reply))

    def send_command(self, cmd: Command, timeout_s: float = 2.0, t_sim_s: float = 0.0) -> CommandReply:
        """Send ``cmd`` and wait for the service's reply; CommandTimeout if none comes."""
        with self._lock:
            seq, self._cmd_seq = self._cmd_seq, (self._cmd_seq + 1) & _U32
        cmd = dataclasses.replace(cmd, sysid=self.node_id, seq=seq, t_sim_s=t_sim_s)
        buf = encode_command(cmd)
        key = self.keys.cmd
        replies = self._require_session().get(key, payload=buf, timeout=timeout_s)
        self._count_tx(key, len(buf))
        for reply in replies:
            if reply.ok is None:
                continue
            data = reply.ok.payload.to_bytes()
            try:
                ans = decode(data, kinds=_REPLY_KINDS)
                assert isinstance(ans, CommandReply)  # the only kind allowed
            except DecodeError as e:
                self._reject(key, len(data), e)
                continue
            with self._lock:
                self._count_rx(key, len(data))
            if ans.in_reply_to == seq:
                return ans
        raise CommandTimeout(f"no reply to {cmd.code.name} on {key} within {timeout_s} s")
