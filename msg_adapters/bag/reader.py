"""rosbag2 MCAP reader (:func:`read_bag`, :func:`inspect_bag`): hostile-input rules in :mod:`msg_adapters.bag`."""

from __future__ import annotations

import heapq
import io
import os
import struct
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from msg_adapters.bag.types import MCAP_MAGIC, BagMessage, message_class, normalize_type_name
from pgo_chordal.core.errors import BagError

_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc

# --------------------------------------------------------------------------- reader
SkipCallback = Callable[[str], None]

# A chunk may decompress to at most max(64 MiB, 1024 x its compressed size): real bags are
# far below, a corrupt or hostile size field is not (zstandard allocates what it is told).
_MAX_CHUNK_FLOOR = 64 << 20
_MAX_CHUNK_RATIO = 1024
_DETAIL_LIMIT = 200


class BagSkippedChannelWarning(UserWarning):
    """Channels of a bag were skipped, or a recovered file ended in a damaged or unfinished record."""


class _Corrupt(Exception):
    """Internal: a structural problem found by our own checks (turned into a BagError)."""


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a bag file as :func:`inspect_bag` sees it.

    ``type_name`` is ``pkg/msg/Type`` (``None`` without a usable schema); ``message_count``
    comes from the file's statistics (``None`` when it has none); ``known_type`` says
    whether an rclpy class for the type is installed (:func:`deserialize` works);
    ``problem`` is why :func:`read_bag` skips the channel, ``None`` when it does not.
    """

    file: str
    channel_id: int
    topic: str
    type_name: str | None
    message_encoding: str
    message_count: int | None
    known_type: bool
    problem: str | None

    @property
    def usable(self) -> bool:
        return self.problem is None


@dataclass(frozen=True)
class BagInspection:
    """Channels of every file of a bag, checked against the types expected on some topics."""

    path: str
    channels: tuple[ChannelInfo, ...]
    expected_types: dict[str, str]

    def topics(self) -> dict[str, str]:
        """``topic -> pkg/msg/Type`` of the usable channels (the first channel of a topic wins)."""
        out: dict[str, str] = {}
        for channel in self.channels:
            if channel.usable:
                out.setdefault(channel.topic, channel.type_name)
        return out

    @property
    def wrong_type_topics(self) -> dict[str, str]:
        """Expected topics that carry another type: ``topic -> the type found`` (those channels are skipped)."""
        out: dict[str, str] = {}
        for channel in self.channels:
            expected = self.expected_types.get(channel.topic)
            if expected is not None and channel.type_name is not None and channel.type_name != expected:
                out.setdefault(channel.topic, channel.type_name)
        return out

    @property
    def missing_topics(self) -> list[str]:
        """Expected topics without any usable channel."""
        usable = self.topics()
        return [topic for topic in self.expected_types if topic not in usable]

    @property
    def problems(self) -> list[str]:
        """One sentence per skipped channel and per usable channel whose type is not installed."""
        out = []
        for c in self.channels:
            where = f"{c.file}: channel {c.channel_id} on {c.topic}"
            if c.problem is not None:
                out.append(f"{where} is skipped: {c.problem}")
            elif not c.known_type:
                out.append(f"{where} has type {c.type_name}, which is not installed: its messages "
                           "cannot be deserialized")
        return out


def _short(text: str, limit: int = _DETAIL_LIMIT) -> str:
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _describe(exc: BaseException) -> str:
    text = str(exc)
    if isinstance(exc, _Corrupt):
        return _short(text)
    return _short(f"{type(exc).__name__}: {text}" if text else type(exc).__name__)


def _reporter(on_skip: SkipCallback | None) -> SkipCallback:
    if on_skip is not None:
        return on_skip
    return lambda message: warnings.warn(message, BagSkippedChannelWarning, stacklevel=3)


def _normalized_expected(expected_types: dict[str, str] | None) -> dict[str, str]:
    return {str(topic): normalize_type_name(t) for topic, t in (expected_types or {}).items()}


def _channel_type(schema, channel, expected_types: dict[str, str]) -> tuple[str | None, str | None]:
    """``(type_name or None, why the channel is unusable or None)``."""
    if schema is None:
        return None, "it has no schema, so its message type is unknown"
    try:
        type_name = normalize_type_name(str(schema.name))
    except BagError:
        return None, f"its schema name {_short(repr(schema.name), 80)} is not a ROS 2 message type"
    if channel.message_encoding != "cdr":
        return type_name, f"message encoding {_short(repr(channel.message_encoding), 40)} is not cdr"
    expected = expected_types.get(channel.topic)
    if expected is not None and type_name != expected:
        return type_name, f"wrong type: it carries {type_name}, but {channel.topic} must carry {expected}"
    return type_name, None


class _ChannelGate:
    """Per file: which channels' messages are yielded (and as which type); reports each skip once."""

    def __init__(self, file: Path, topics: frozenset[str] | None, expected_types: dict[str, str],
                 report: SkipCallback) -> None:
        self.file, self.topics, self.expected_types, self.report = file, topics, expected_types, report
        self._types: dict[int, str | None] = {}

    def type_of(self, schema, channel) -> str | None:
        """The type to yield the channel's messages as, or ``None`` to drop them."""
        if self.topics is not None and channel.topic not in self.topics:
            return None
        try:
            return self._types[channel.id]
        except KeyError:
            pass
        type_name, problem = _channel_type(schema, channel, self.expected_types)
        if problem is not None:
            self.report(f"{self.file}: skipping channel {channel.id} on {channel.topic}: {problem}")
            type_name = None
        self._types[channel.id] = type_name
        return type_name


def _bag_files(path: Path) -> list[Path]:
    """The MCAP files of a bag: the file itself, or those a bag directory's metadata.yaml lists."""
    if not path.exists():
        raise BagError(str(path), "no such bag (file or directory)")
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(str(path), "not a regular file or a bag directory")
    meta_path = path / "metadata.yaml"
    if not meta_path.is_file():
        raise BagError(str(path), "bag directory has no metadata.yaml")
    try:
        meta = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
        info = meta["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "")
        files = info["relative_file_paths"]
        compression_mode = info.get("compression_mode") or ""
    except (yaml.YAMLError, OSError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as exc:
        raise BagError(str(meta_path), f"unreadable rosbag2 metadata: {_describe(exc)}") from None
    if storage != "mcap":
        raise BagError(str(meta_path), f"storage {_short(repr(storage), 40)} is not supported (only mcap)")
    if compression_mode:
        raise BagError(str(meta_path), f"compression mode {_short(repr(compression_mode), 40)} is not supported "
                                       "(MCAP chunk compression is)")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise BagError(str(meta_path), "relative_file_paths is not a list of file names")
    if not files:
        raise BagError(str(meta_path), "metadata.yaml lists no files")
    out = []
    for name in files:
        relative = Path(name)
        if relative.is_absolute() or ".." in relative.parts:
            raise BagError(str(meta_path), f"relative_file_paths entry {_short(repr(name), 80)} is not a file "
                                           "inside the bag directory")
        if not (path / relative).is_file():
            raise BagError(str(path / relative), f"listed in {meta_path} but missing")
        out.append(path / relative)
    return out


def _open_stream(file: Path) -> tuple[io.BufferedReader, int]:
    """The file opened for reading and its size; empty files and bad magic are refused here."""
    try:
        stream = open(file, "rb")  # the caller closes it
        size = os.fstat(stream.fileno()).st_size
    except OSError as exc:
        raise BagError(str(file), f"cannot open: {exc.strerror or exc}") from None
    head = stream.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        stream.close()
        if size == 0:
            raise BagError(str(file), "empty file (0 bytes): not an MCAP bag")
        if MCAP_MAGIC.startswith(head):
            raise BagError(str(file), f"truncated MCAP file: only {size} bytes, the magic is incomplete")
        raise BagError(str(file), "not an MCAP file (bad magic)")
    return stream, size


def _check_summary(summary, data_end: int) -> None:
    """What the reader relies on: chunks inside the data section, not overlapping; schemas exist."""
    end = len(MCAP_MAGIC)
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start, length = index.chunk_start_offset, index.chunk_length
        if start < end or length < 9 or start + length > data_end:
            raise _Corrupt(f"chunk index entry (offset {start}, length {length}) lies outside the data "
                           f"section or overlaps another chunk (data section ends at byte {data_end})")
        end = start + length
    for channel in summary.channels.values():
        if channel.schema_id != 0 and channel.schema_id not in summary.schemas:
            raise _Corrupt(f"channel {channel.id} ({channel.topic}) refers to schema {channel.schema_id}, "
                           "which the summary does not hold")


def _open_complete(file: Path):
    """Open a finished MCAP file: magic at both ends, footer, sane summary; else :class:`BagError`.

    Returns ``(stream, summary, size)``; the caller closes the stream.
    """
    stream, size = _open_stream(file)
    try:
        tail = b""
        if size >= 2 * len(MCAP_MAGIC) + _FOOTER_RECORD_SIZE:
            stream.seek(-len(MCAP_MAGIC), io.SEEK_END)
            tail = stream.read()
        if tail != MCAP_MAGIC:
            raise BagError(str(file), "truncated or unfinished MCAP file (no closing magic): "
                                      "the writer did not close it; read_bag(..., recover=True) reads "
                                      "its complete chunks")
        stream.seek(-(len(MCAP_MAGIC) + _FOOTER_RECORD_SIZE), io.SEEK_END)
        opcode, length, summary_start, _summary_offset_start = struct.unpack("<BQQQ", stream.read(25))
        if opcode != Opcode.FOOTER or length != _FOOTER_RECORD_SIZE - 9:
            raise _Corrupt("no footer record before the closing magic")
        footer_offset = size - len(MCAP_MAGIC) - _FOOTER_RECORD_SIZE
        if summary_start == 0:
            raise BagError(str(file), "MCAP file has no summary section")
        if not len(MCAP_MAGIC) <= summary_start <= footer_offset:
            raise _Corrupt(f"footer points the summary at byte {summary_start}, outside the file")
        stream.seek(0)
        reader = SeekingReader(stream, validate_crcs=True, record_size_limit=size)
        summary = reader.get_summary()
        if summary is None:
            raise BagError(str(file), "MCAP file has no summary section")
        _check_summary(summary, summary_start)
    except BagError:
        stream.close()
        raise
    except Exception as exc:  # the mcap reader has no common base class for damaged input
        stream.close()
        raise BagError(str(file), f"corrupt MCAP file ({size} bytes): {_describe(exc)}") from None
    return stream, summary, size


def _chunk_records(chunk: Chunk) -> list:
    """The records of a chunk, CRC-checked, refusing absurd decompressed sizes first."""
    limit = max(_MAX_CHUNK_FLOOR, _MAX_CHUNK_RATIO * len(chunk.data))
    if chunk.uncompressed_size > limit:
        raise _Corrupt(f"chunk claims {chunk.uncompressed_size} bytes uncompressed from {len(chunk.data)}")
    return breakup_chunk(chunk, validate_crc=True)


def _read_indexed_chunk(stream, index) -> list:
    """The records of the chunk a summary's chunk index points at (bounds checked by _check_summary)."""
    stream.seek(index.chunk_start_offset)
    opcode, length = struct.unpack("<BQ", stream.read(9))
    if opcode != Opcode.CHUNK or 9 + length > index.chunk_length:
        raise _Corrupt("no chunk record of the indexed length at this offset")
    body = stream.read(length)
    if len(body) != length:
        raise _Corrupt("chunk record cut short")
    return _chunk_records(Chunk.read(ReadDataStream(io.BytesIO(body))))


def _indexed_messages(file: Path, stream, summary, gate: _ChannelGate) -> Iterator[BagMessage]:
    """Messages of a finished file in log-time order (ties: file order), one chunk decoded at a time.

    A heap holds chunk indexes keyed by their first log time and decoded messages keyed by
    theirs; a chunk is decoded when its key comes up, so messages leave in time order
    across overlapping chunks (what rosbag2's player and mcap's reader do).
    """
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    wanted = None if gate.topics is None else {
        cid for cid, c in summary.channels.items() if c.topic in gate.topics}
    queue: list = []
    for number, index in enumerate(chunks):
        if wanted is not None and index.message_index_offsets and not wanted & index.message_index_offsets.keys():
            continue
        heapq.heappush(queue, (index.message_start_time, 0, index.chunk_start_offset, number, index))
    yielded = 0
    while queue:
        log_time, kind, offset, number, item = heapq.heappop(queue)
        if kind == 1:
            yielded += 1
            yield item
            continue
        try:
            records = _read_indexed_chunk(stream, item)
            for position, record in enumerate(records):
                if not isinstance(record, Message):
                    continue
                channel = summary.channels.get(record.channel_id)
                if channel is None:
                    raise _Corrupt(f"message {position} refers to channel {record.channel_id}, "
                                   "which is not declared")
                schema = summary.schemas.get(channel.schema_id) if channel.schema_id else None
                type_name = gate.type_of(schema, channel)
                if type_name is not None:
                    message = BagMessage(channel.topic, type_name, int(record.log_time), bytes(record.data))
                    heapq.heappush(queue, (message.stamp_ns, 1, offset, position, message))
        except Exception as exc:
            raise BagError(str(file), f"corrupt chunk at byte offset {offset} (chunk {number + 1} of "
                                      f"{len(chunks)}, after {yielded} message(s)): {_describe(exc)}") from None


def _recovered_records(file: Path, stream, size: int, report: SkipCallback):
    """Schema / Channel / Message records in file order, up to the first damaged or missing byte."""
    reader = StreamReader(stream, skip_magic=False, emit_chunks=True, validate_crcs=True,
                          record_size_limit=size)
    count = 0
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                chunk_records = _chunk_records(record)
                count += sum(isinstance(r, Message) for r in chunk_records)
                yield from chunk_records
            else:
                count += isinstance(record, Message)
                yield record
    except Exception as exc:  # the tail of a killed writer's file, or damage
        report(f"{file}: read {count} message(s); the rest, from about byte {stream.tell()} of {size}, "
               f"is unfinished or damaged ({_describe(exc)})")


def _recovered_messages(file: Path, stream, size: int, gate: _ChannelGate) -> Iterator[BagMessage]:
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    for record in _recovered_records(file, stream, size, gate.report):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                gate.report(f"{file}: message on undeclared channel {record.channel_id} at log time "
                            f"{record.log_time}: stopping here")
                return
            type_name = gate.type_of(schemas.get(channel.schema_id), channel)
            if type_name is not None:
                yield BagMessage(channel.topic, type_name, int(record.log_time), bytes(record.data))


def _messages_of(file: Path, topics: frozenset[str] | None, recover: bool, expected_types: dict[str, str],
                 report: SkipCallback) -> Iterator[BagMessage]:
    gate = _ChannelGate(file, topics, expected_types, report)
    if recover:
        stream, size = _open_stream(file)
        with stream:
            stream.seek(0)
            yield from _recovered_messages(file, stream, size, gate)
        return
    stream, summary, _size = _open_complete(file)
    with stream:
        yield from _indexed_messages(file, stream, summary, gate)


def read_bag(path: str | Path, topics: Iterable[str] | None = None, *, recover: bool = False,
             expected_types: dict[str, str] | None = None, on_skip: SkipCallback | None = None
             ) -> Iterator[BagMessage]:
    """The messages of a bag (a ``.mcap`` file or a rosbag2 bag directory), in log-time order per file.

    ``topics`` keeps only those topics. The bag's files are checked when this is called
    (missing, empty, not MCAP, truncated, unfinished, inconsistent summary -- with
    ``recover``: missing, empty, not MCAP -- :class:`BagError` naming the file); damage
    inside a chunk is raised when iteration reaches it, naming the chunk's byte offset
    and how many messages came before.
    ``recover=True`` reads a file a killed writer left unfinished: the messages of its
    complete records, in file order, then one report of where it stopped.

    Channels whose messages cannot be used are skipped, each reported once through
    ``on_skip(message)`` (default: a :class:`BagSkippedChannelWarning`): no schema, a
    schema name that is no ROS type, an encoding other than CDR, or -- for topics in
    ``expected_types`` (``topic -> pkg/msg/Type``) -- another type. A well-formed type
    that is not installed is *not* skipped (the CDR is yielded; :func:`deserialize`
    raises). :func:`inspect_bag` reports all of this without reading the messages.
    """
    files = _bag_files(Path(path))
    selected = None if topics is None else frozenset([topics] if isinstance(topics, str) else topics)
    expected = _normalized_expected(expected_types)
    report = _reporter(on_skip)
    for file in files:  # fail now, not at the first next(), for what can be known without reading
        (_open_stream(file) if recover else _open_complete(file))[0].close()

    def generate() -> Iterator[BagMessage]:
        for file in files:
            yield from _messages_of(file, selected, recover, expected, report)

    return generate()


def _known_type(type_name: str | None) -> bool:
    if type_name is None:
        return False
    try:
        message_class(type_name)
    except BagError:
        return False
    return True


def inspect_bag(path: str | Path, expected_types: dict[str, str] | None = None, *,
                recover: bool = False) -> BagInspection:
    """Every channel of a bag with its type, message count, and why :func:`read_bag` would skip it.

    For a finished bag only the summary is read. ``recover=True`` scans an unfinished file
    (counting the messages of its complete records). Give ``expected_types``
    (``topic -> pkg/msg/Type``) to learn which of those topics carry another type
    (:attr:`BagInspection.wrong_type_topics`) or none at all
    (:attr:`BagInspection.missing_topics`); :attr:`BagInspection.problems` has one
    sentence per channel to warn about. Structural damage raises :class:`BagError`.
    """
    expected = _normalized_expected(expected_types)
    channels: list[ChannelInfo] = []
    for file in _bag_files(Path(path)):
        if recover:
            found, counts = _scan_channels(file)
        else:
            stream, summary, _size = _open_complete(file)
            stream.close()
            counts = dict(summary.statistics.channel_message_counts) if summary.statistics else None
            found = [(summary.schemas.get(c.schema_id) if c.schema_id else None, c)
                     for c in summary.channels.values()]
        for schema, channel in found:
            type_name, problem = _channel_type(schema, channel, expected)
            channels.append(ChannelInfo(str(file), int(channel.id), channel.topic, type_name,
                                        channel.message_encoding,
                                        None if counts is None else int(counts.get(channel.id, 0)),
                                        _known_type(type_name), problem))
    return BagInspection(str(path), tuple(channels), expected)


def _scan_channels(file: Path) -> tuple[list, dict[int, int]]:
    stream, size = _open_stream(file)
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    counts: dict[int, int] = {}
    with stream:
        stream.seek(0)
        for record in _recovered_records(file, stream, size, lambda message: None):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels.setdefault(record.id, record)
            elif isinstance(record, Message):
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
    return [(schemas.get(c.schema_id) if c.schema_id else None, c) for c in channels.values()], counts


def bag_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The MCAP metadata records of a (finished) bag, ``name -> {key: value}`` (a later file's record of the
    same name wins), the writer's ``rosbag2`` record included. :class:`BagError` as :func:`inspect_bag`."""
    records: dict[str, dict[str, str]] = {}
    for file in _bag_files(Path(path)):
        stream, _summary, _size = _open_complete(file)
        try:
            reader = SeekingReader(stream, validate_crcs=True)
            records.update({record.name: dict(record.metadata) for record in reader.iter_metadata()})
        except Exception as exc:  # the mcap reader has no common base class for damaged input
            raise BagError(str(file), f"corrupt MCAP metadata: {_describe(exc)}") from None
        finally:
            stream.close()
    return records


def bag_topics(path: str | Path) -> dict[str, str]:
    """``topic -> pkg/msg/Type`` of every usable channel in a (finished) bag, in channel order."""
    return inspect_bag(path).topics()
