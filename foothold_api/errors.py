"""Typed errors shared by every footholds package."""

from __future__ import annotations

__all__ = ["FootholdsError", "ConfigError", "MessageError", "DecodeError", "TransportError"]


class FootholdsError(Exception):
    """Base class of every error raised on purpose by footholds."""


class ConfigError(FootholdsError, ValueError):
    """A configuration value or key is invalid (names the key and the valid choices)."""


class MessageError(FootholdsError, ValueError):
    """A message object violates its invariants (shape, finiteness, range)."""


class DecodeError(MessageError):
    """Bytes on the wire could not be decoded into a valid message."""


class TransportError(FootholdsError, RuntimeError):
    """A socket could not be set up as asked (for example an insecure remote bind)."""
