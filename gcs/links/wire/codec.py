"""Decode any mavswarm payload: the one place that knows every kind (docs/zenoh.md)."""

from __future__ import annotations

from gcs.links.wire.command import (
    COMMAND_FIXED,
    REPLY_FIXED,
    Command,
    CommandReply,
    decode_command,
    decode_command_reply,
)
from gcs.links.wire.header import DecodeError, Kind, RejectReason, decode_header
from gcs.links.wire.state import (
    STATE_LIMITED_SIZE,
    TELEMETRY_SIZE,
    StateFull,
    StateLimited,
    Telemetry,
    decode_full,
    decode_limited,
    decode_telemetry,
    state_full_size,
)
from gcs.links.wire.status import STATUS_FIXED, ServiceStatus, decode_service_status

__all__ = ["decode", "message_size", "Message"]

Message = StateLimited | StateFull | Telemetry | Command | CommandReply | ServiceStatus


def decode(buf: bytes, *, kinds: frozenset[Kind] | None = None, sysid: int | None = None) -> Message:
    """Decode any payload; ``kinds``: the kinds allowed on this key; ``sysid``: the key's sysid.

    Returns StateLimited | StateFull | Telemetry | Command | CommandReply | ServiceStatus.
    """
    buf = bytes(buf)
    h = decode_header(buf)
    if kinds is not None and h.kind not in kinds:
        raise DecodeError(RejectReason.BAD_KIND, f"kind {h.kind.name} does not belong on this key")
    if sysid is not None and h.sysid != sysid:
        raise DecodeError(RejectReason.SYSID_MISMATCH,
                          f"sender sysid {h.sysid} on the key of sysid {sysid}")
    if h.kind is Kind.STATE_LIMITED:
        return decode_limited(buf, h)
    if h.kind is Kind.STATE_FULL:
        return decode_full(buf, h)
    if h.kind is Kind.TELEMETRY:
        return decode_telemetry(buf, h)
    if h.kind is Kind.COMMAND:
        return decode_command(buf, h)
    if h.kind is Kind.SERVICE_STATUS:
        return decode_service_status(buf, h)
    return decode_command_reply(buf, h)


def message_size(kind: Kind, horizon: int = 10) -> int:
    """Bytes on the wire of a message of ``kind`` (commands: without their text; service
    status: its fixed part, without scenario, slots and edges)."""
    return {Kind.STATE_LIMITED: STATE_LIMITED_SIZE,
            Kind.STATE_FULL: state_full_size(horizon),
            Kind.TELEMETRY: TELEMETRY_SIZE,
            Kind.COMMAND: COMMAND_FIXED.size,
            Kind.COMMAND_REPLY: REPLY_FIXED.size,
            Kind.SERVICE_STATUS: STATUS_FIXED.size}[Kind(kind)]
