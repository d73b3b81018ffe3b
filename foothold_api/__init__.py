"""The seam between the mapping service and its clients.

Message types (:mod:`foothold_api.messages`), the byte codec
(:mod:`foothold_api.codec`), ZeroMQ transports (:mod:`foothold_api.transport`)
and the configuration loader shared by every package
(:mod:`foothold_api.config`). This package imports nothing else of ours.
The wire format is specified in ``PROTOCOL.md`` beside this file.
"""

from foothold_api.errors import (
    ConfigError,
    DecodeError,
    FootholdsError,
    MessageError,
    TransportError,
)
from foothold_api.messages import (
    ConvexFoothold,
    ErrorReply,
    FootholdSet,
    Header,
    PointCloudFrame,
    Request,
    RobotState,
    ServiceStatus,
)

__all__ = [
    "ConfigError",
    "ConvexFoothold",
    "DecodeError",
    "ErrorReply",
    "FootholdSet",
    "FootholdsError",
    "Header",
    "MessageError",
    "PointCloudFrame",
    "Request",
    "RobotState",
    "ServiceStatus",
    "TransportError",
]
