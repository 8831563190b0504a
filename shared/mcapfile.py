"""MCAP recordings of the bus: writing samples as they arrive, reading them back.

One channel per (key expression, encoding): a key whose payloads change schema gets a second
channel rather than losing data. Payloads of a known schema are stored as ``msgpack`` messages
with the model's JSON schema (schema encoding ``jsonschema``); anything else keeps its bytes
with the Zenoh encoding as the message encoding. Every channel's metadata carries the original
Zenoh encoding string, so replay can publish each payload exactly as it came.

Reading streams the file record by record, so a recording cut short (the recorder killed with
SIGKILL) still yields every message of its complete chunks.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .codec import model_for_schema, schema_of_encoding
from .errors import RecordingError

__all__ = ["RecordedMessage", "RecordingInfo", "RecordingWriter", "read_info", "read_messages"]

log = logging.getLogger("telepick.mcap")

PROFILE = "telepick"
ENCODING_KEY = "zenoh_encoding"


class RecordingWriter:
    """Thread-safe MCAP writer for bus samples; chunks are compressed with zstd.

    Call :meth:`flush` regularly (the recorder does, twice a second): it closes the chunk in
    progress, so a crash loses at most what arrived since.
    """

    def __init__(self, path: Path | str, *, chunk_size: int = 4 * 1024 * 1024) -> None:
        self.path = Path(path)
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        except OSError as error:
            raise RecordingError(f"cannot write {self.path}: {error.strerror}") from error
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="telepick")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.bytes = 0
        self._finished = False

    def _channel(self, key: str, encoding: str) -> int:
        channel = self._channels.get((key, encoding))
        if channel is not None:
            return channel
        schema_name = schema_of_encoding(encoding)
        model = model_for_schema(schema_name) if schema_name else None
        if model is not None:
            schema_id = self._schemas.get(model.schema_name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=model.schema_name,
                    encoding="jsonschema",
                    data=json.dumps(model.model_json_schema()).encode(),
                )
                self._schemas[model.schema_name] = schema_id
            message_encoding = "msgpack"
        else:
            schema_id, message_encoding = 0, encoding or "zenoh/bytes"
        channel = self._writer.register_channel(
            topic=key, message_encoding=message_encoding, schema_id=schema_id, metadata={ENCODING_KEY: encoding}
        )
        self._channels[(key, encoding)] = channel
        return channel

    def write(self, key: str, payload: bytes, encoding: str, *, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one sample (any thread)."""
        with self._lock:
            if self._finished:
                return
            channel = self._channel(key, encoding)
            sequence = self._sequence.get(channel, 0)
            self._sequence[channel] = sequence + 1
            self._writer.add_message(
                channel_id=channel,
                log_time=log_time_ns,
                data=payload,
                publish_time=publish_time_ns or log_time_ns,
                sequence=sequence,
            )
            self.messages += 1
            self.bytes += len(payload)

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file."""
        with self._lock:
            if not self._finished:
                self._writer.flush()

    def finish(self) -> None:
        """Write the summary and footer and close the file."""
        with self._lock:
            if self._finished:
                return
            self._finished = True
            self._writer.finish()
            self._file.close()


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    key: str
    payload: bytes
    encoding: str
    log_time_ns: int
    publish_time_ns: int


@dataclass
class ChannelInfo:
    id: int
    key: str
    message_encoding: str
    zenoh_encoding: str
    schema: str
    messages: int = 0


@dataclass
class RecordingInfo:
    path: str
    channels: list[ChannelInfo] = field(default_factory=list)
    schemas: list[str] = field(default_factory=list)
    messages: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    complete: bool = True  # False when the file ends before its footer (a killed recorder)

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None or self.end_ns is None else (self.end_ns - self.start_ns) / 1e9

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "messages": self.messages,
            "duration_s": round(self.duration_s, 6),
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "complete": self.complete,
            "schemas": self.schemas,
            "channels": [vars(c) for c in self.channels],
        }


def _records(path: Path, state: dict[str, bool]) -> Iterator[Any]:
    try:
        stream = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as error:
        raise RecordingError(f"cannot read {path}: {error.strerror}") from error
    with stream:
        reader = StreamReader(stream, record_size_limit=1 << 31)
        try:
            yield from reader.records
        except Exception as error:  # a cut-off file ends in a partial record
            if not state.get("started"):
                raise RecordingError(f"{path} is not an MCAP file: {error}") from error
            state["complete"] = False
            log.warning("%s ends early (%s): reading what was written before", path, type(error).__name__)


def read_messages(path: Path | str, state: dict[str, bool] | None = None) -> Iterator[tuple[ChannelInfo, RecordedMessage]]:
    """Every message in file order, with its channel; tolerant of a truncated file."""
    path = Path(path)
    state = state if state is not None else {}
    schemas: dict[int, str] = {}
    channels: dict[int, ChannelInfo] = {}
    for record in _records(path, state):
        state["started"] = True
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = ChannelInfo(
                record.id,
                record.topic,
                record.message_encoding,
                record.metadata.get(ENCODING_KEY, record.message_encoding),
                schemas.get(record.schema_id, ""),
            )
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                log.warning("%s: message on unknown channel %d skipped", path, record.channel_id)
                continue
            yield channel, RecordedMessage(
                channel.key, bytes(record.data), channel.zenoh_encoding, record.log_time, record.publish_time
            )


def read_info(path: Path | str) -> RecordingInfo:
    """Channels, schemas, counts and time span of a recording (scans the whole file)."""
    state: dict[str, bool] = {}
    info = RecordingInfo(str(path))
    seen: dict[int, ChannelInfo] = {}
    for channel, message in read_messages(path, state):
        if channel.id not in seen:
            seen[channel.id] = channel
        channel.messages += 1
        info.messages += 1
        info.start_ns = message.log_time_ns if info.start_ns is None else min(info.start_ns, message.log_time_ns)
        info.end_ns = message.log_time_ns if info.end_ns is None else max(info.end_ns, message.log_time_ns)
    info.complete = state.get("complete", True)
    info.channels = sorted(seen.values(), key=lambda c: c.id)
    info.schemas = sorted({c.schema for c in info.channels if c.schema})
    return info
