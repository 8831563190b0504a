"""Every error telepick raises on purpose derives from :class:`TelepickError`.

    TelepickError
    ├── ConfigError        a setting or a config file is invalid
    ├── DecodeError        a payload is malformed, truncated or of another schema
    ├── BusError           the Zenoh session cannot be opened or used
    │   └── QueryError     a query got no reply, an error reply, or timed out
    ├── RecordingError     an MCAP file cannot be written or read
    └── InputError         a command's input (file, data set, argument) is unusable
"""

from __future__ import annotations

__all__ = [
    "BusError",
    "ConfigError",
    "DecodeError",
    "InputError",
    "QueryError",
    "RecordingError",
    "TelepickError",
]


class TelepickError(Exception):
    """Base of telepick's own errors."""


class ConfigError(TelepickError):
    """A setting or a configuration file is invalid."""


class DecodeError(TelepickError):
    """A payload cannot be decoded into the expected message model."""


class BusError(TelepickError):
    """The bus cannot be opened or used."""


class QueryError(BusError):
    """A query got no usable reply."""


class RecordingError(TelepickError):
    """An MCAP recording cannot be written or read."""


class InputError(TelepickError):
    """Input given to a command cannot be used."""
