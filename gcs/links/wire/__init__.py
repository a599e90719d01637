"""The binary payloads on the Zenoh bus (docs/zenoh.md): header, state, telemetry, commands, status.

``header`` knows nothing of the kinds' bodies; ``state``, ``command`` and ``status`` each
build on it alone; ``codec`` dispatches on the kind. This package re-exports their names.
"""

from gcs.links.wire.codec import Message, decode, message_size
from gcs.links.wire.command import (
                                    COMMAND_FIXED,
                                    MAX_MESSAGE,
                                    MAX_TEXT,
                                    REPLY_FIXED,
                                    Command,
                                    CommandCode,
                                    CommandReply,
                                    ReplyStatus,
                                    encode_command,
                                    encode_command_reply,
)
from gcs.links.wire.header import (
                                    HEADER,
                                    INFO_CODES,
                                    MAGIC,
                                    VERSION,
                                    DecodeError,
                                    Failsafe,
                                    Header,
                                    Kind,
                                    RejectReason,
                                    Role,
                                    WireMode,
                                    decode_header,
                                    info_code,
                                    info_of_code,
)
from gcs.links.wire.state import (
                                    MAX_HORIZON,
                                    StateFull,
                                    StateLimited,
                                    Telemetry,
                                    encode_state_full,
                                    encode_state_limited,
                                    encode_telemetry,
)
from gcs.links.wire.status import (
                                    MAX_EDGES,
                                    MAX_SCENARIO_BYTES,
                                    STATUS_FIXED,
                                    ServicePhase,
                                    ServiceStatus,
                                    encode_service_status,
                                    make_status,
)

__all__ = [
    "COMMAND_FIXED", "HEADER", "MAGIC", "MAX_EDGES", "MAX_HORIZON", "MAX_MESSAGE", "MAX_SCENARIO_BYTES", "MAX_TEXT",
    "REPLY_FIXED", "STATUS_FIXED", "VERSION", "Command", "CommandCode", "CommandReply", "DecodeError", "Failsafe",
    "Header", "INFO_CODES", "Kind", "Message", "RejectReason", "ReplyStatus", "Role", "ServicePhase",
    "ServiceStatus", "info_code", "info_of_code", "StateFull", "StateLimited", "Telemetry", "WireMode", "decode",
    "decode_header",
    "encode_command", "encode_command_reply", "encode_service_status", "encode_state_full", "encode_state_limited",
    "encode_telemetry", "make_status", "message_size",
]
