"""rosbag2-compatible MCAP bags: a symmetric writer and reader of serialised ROS 2 messages.

What :class:`BagWriter` writes is what rosbag2's MCAP storage plugin (Jazzy) writes, so
``ros2 bag``, Foxglove and the ``rosbags`` reader open it:

* header profile ``"ros2"``;
* one Schema per message type, named ``pkg/msg/Type``, encoding ``"ros2msg"``, whose data
  is the full message definition: the type's ``.msg`` text, then for every dependency a
  line of 80 ``=``, a line ``MSG: pkg/Type`` and that type's text (the ``rosbags``
  Jazzy typestore generates it: deterministic, comments stripped);
* one Channel per topic, message encoding ``"cdr"``, channel metadata
  ``offered_qos_profiles`` (rosbag2 metadata version 9 YAML) and ``topic_type_hash``
  (``RIHS01_...``);
* Message records with ``log_time = publish_time = stamp_ns`` and a per-topic sequence
  number counting from 1 (messages given as rclpy objects are serialised by rclpy, then
  their alignment padding zeroed, :func:`canonical_cdr`);
* on close, a Metadata record ``"rosbag2"`` holding ``serialized_metadata`` (the bag's
  ``metadata.yaml`` content), then mcap's summary section (schemas, channels,
  statistics, chunk and metadata indexes).

Bag forms (the same for reading and writing): a path ending in ``.mcap`` is a single
file; any other path is a rosbag2 bag *directory* holding ``<name>_0.mcap`` and
``metadata.yaml``.

Determinism: nothing depends on the wall clock or the machine, so writing the same
messages with the same stamps gives byte-identical files (zstd chunk compression at a
fixed level is deterministic for a given zstandard version).

The reader (:func:`read_bag`) yields :class:`BagMessage` records (raw CDR bytes);
:func:`deserialize` turns one into an rclpy message object; :func:`inspect_bag` lists
the channels (type, count, problems) from the summary without reading messages.

Hostile or damaged input -- what the reader does, case by case (never a raw
``struct.error`` / ``IndexError`` / decompressor traceback: every exception of the mcap
library, zstandard or lz4 on a damaged file becomes a :class:`~pgo_chordal.core.errors.BagError`
``"<file>: <reason>"``):

* **Structurally broken file -> BagError** naming the file: missing, empty (0 bytes),
  bad or incomplete magic, no closing magic (truncated / unfinished: the message points
  at ``recover=True``), no footer or summary, a summary whose chunk index points outside
  the data section or at overlapping chunks, a channel naming an undeclared schema --
  all raised by :func:`read_bag` itself, before any message is yielded. Damage inside a
  chunk (CRC mismatch, bad compressed data, a record that does not fit, a message on an
  undeclared channel, a chunk claiming an absurd decompressed size) is raised when
  iteration reaches it, naming the chunk's byte offset, its number and how many messages
  were yielded before. A bag directory whose ``metadata.yaml`` is unreadable, lists no
  files, lists a path outside the directory or a file that is missing -> BagError naming
  that path.
* **Unusable channel -> skipped and reported once** (``on_skip`` callback, default a
  :class:`BagSkippedChannelWarning`), the other channels are read normally: no schema,
  a schema name that is not a ROS type name, a message encoding other than ``cdr``, and
  -- when the caller gives ``expected_types`` -- a topic carrying another type than
  expected (``/odom`` with ``geometry_msgs/msg/PoseStamped``). :func:`inspect_bag`
  reports the same per channel (``wrong_type_topics``, ``missing_topics``,
  ``problems``), so a replay can warn and skip before it starts.
* **Unknown but well-formed type** (``my_pkg/msg/Foo`` with its ``ros2msg`` schema):
  *not* skipped, its CDR is yielded as for any type; :func:`deserialize` raises a
  BagError because no class is installed (``inspect_bag`` marks ``known_type=False``).
  Classes are only imported from installed ROS interface packages (a type name from a
  file never imports an arbitrary module).
* **Time**: log times are yielded in non-decreasing order per file, whatever order the
  messages were written in (out-of-order stamps, time jumping backwards); equal log
  times (duplicated stamps) keep their file order, and no message is dropped or merged.
  ``recover=True`` yields file order. Multi-file bags are read file after file.
* **recover=True** on a damaged or unfinished file yields every message before the
  first bad byte, then reports once (``on_skip`` / warning) where and why it stopped.
"""

from __future__ import annotations

import copy
import functools
import heapq
import importlib
import importlib.util
import io
import os
import re
import struct
import warnings
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, MetadataIndex, Schema, SummaryOffset
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from pgo_chordal import __version__ as _PGO_VERSION
from pgo_chordal.core.errors import BagError

__all__ = [
    "BagMessage",
    "BagWriter",
    "BagInspection",
    "BagSkippedChannelWarning",
    "ChannelInfo",
    "bag_topics",
    "canonical_cdr",
    "deserialize",
    "inspect_bag",
    "message_class",
    "message_definition",
    "normalize_type_name",
    "read_bag",
    "type_hash",
    "type_name_of",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
ROSBAG2_METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
LIBRARY = f"pgo_chordal/{_PGO_VERSION} mcap-python"

# rosbag2 writes "infinite" durations (deadline, lifespan, lease) as RMW_DURATION_INFINITE split in sec/nsec
_INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE,
                "none": CompressionType.NONE, "": CompressionType.NONE}
# ROS 2 interface type names: package and type are identifiers (service / action types
# such as pkg/srv/AddTwoInts_Event are recorded too)
_TYPE_NAME = re.compile(r"(?P<package>[A-Za-z][A-Za-z0-9_]*)/(?P<interface>msg|srv|action)/"
                        r"(?P<name>[A-Za-z][A-Za-z0-9_]*)")


@dataclass(frozen=True)
class BagMessage:
    """One message of a bag: topic, type ``pkg/msg/Type``, log time (ns) and its CDR bytes."""

    topic: str
    type_name: str
    stamp_ns: int
    data: bytes


# --------------------------------------------------------------------------- message types
def normalize_type_name(type_name: str) -> str:
    """``pkg/msg/Type`` from ``pkg/msg/Type`` or ``pkg/Type`` (also ``pkg/srv/..``, ``pkg/action/..``).

    Package and type must be identifiers (letters, digits, ``_``); anything else, e.g. a
    hostile schema name in a bag, is a :class:`BagError`.
    """
    parts = str(type_name).strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    name = "/".join(parts)
    if _TYPE_NAME.fullmatch(name) is None:
        shown = repr(type_name) if len(str(type_name)) <= 80 else f"{str(type_name)[:80]!r}..."
        raise BagError(None, f"not a ROS 2 message type name: {shown} (expected pkg/msg/Type)")
    return name


def type_name_of(msg: Any) -> str:
    """``pkg/msg/Type`` of an rclpy message object (its class lives in module ``pkg.msg._type``)."""
    cls = type(msg)
    package = cls.__module__.split(".")[0]
    return f"{package}/msg/{cls.__name__}"


@functools.lru_cache(maxsize=1)
def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@functools.cache
def message_definition(type_name: str) -> str:
    """The rosbag2 ``ros2msg`` schema text of a type: its definition followed by its dependencies'."""
    type_name = normalize_type_name(type_name)
    try:
        text, _md5 = _typestore().generate_msgdef(type_name, ros_version=2)
    except Exception as exc:  # the typestore raises its own TypesysError / KeyError
        raise BagError(None, f"no message definition for {type_name}: {exc}") from None
    return text


@functools.cache
def type_hash(type_name: str) -> str:
    """The ``RIHS01_...`` type description hash of a type (what Jazzy records as ``topic_type_hash``)."""
    type_name = normalize_type_name(type_name)
    try:
        return _typestore().hash_rihs01(type_name)
    except Exception as exc:
        raise BagError(None, f"no type hash for {type_name}: {exc}") from None


def _is_interface_package(package: str, interface: str) -> bool:
    """Is ``package`` an installed package with an ``interface`` (``msg``, ...) sub-package?

    Decided from the file system, without importing ``package``: type names come from bag
    files, and importing a module runs its code (``antigravity/msg/X`` would open a browser).
    """
    try:
        spec = importlib.util.find_spec(package)  # top-level name: located, not executed
    except (ImportError, ValueError):
        return False
    locations = [] if spec is None else (spec.submodule_search_locations or [])
    return any(os.path.isfile(os.path.join(location, interface, "__init__.py")) for location in locations)


@functools.cache
def message_class(type_name: str) -> type:
    """The rclpy message class of ``pkg/msg/Type`` (imported from ``pkg.msg``).

    Only installed ROS interface packages are imported, and the attribute must be a
    generated message class; otherwise :class:`BagError`.
    """
    package, interface, name = normalize_type_name(type_name).split("/")
    if not _is_interface_package(package, interface):
        raise BagError(None, f"cannot import message type {type_name}: no installed package {package} "
                             f"with a {interface} module")
    try:
        cls = getattr(importlib.import_module(f"{package}.{interface}"), name)
    except (ImportError, AttributeError) as exc:
        raise BagError(None, f"cannot import message type {type_name}: {exc}") from None
    if not (isinstance(cls, type) and hasattr(cls, "get_fields_and_field_types")):
        raise BagError(None, f"cannot import message type {type_name}: not a generated ROS message class")
    return cls


def canonical_cdr(data: bytes, type_name: str) -> bytes:
    """CDR bytes re-encoded by ``rosbags``: the same message, alignment padding zeroed."""
    type_name = normalize_type_name(type_name)
    store = _typestore()
    try:
        return bytes(store.serialize_cdr(store.deserialize_cdr(bytes(data), type_name), type_name))
    except Exception as exc:  # rosbags raises its own SerdeError / KeyError
        raise BagError(None, f"cannot re-encode {type_name} CDR: {exc!r}") from None


def deserialize(msg: BagMessage) -> Any:
    """The rclpy message object of a :class:`BagMessage` (``rclpy.serialization.deserialize_message``)."""
    from rclpy.serialization import deserialize_message

    cls = message_class(msg.type_name)
    try:
        return deserialize_message(msg.data, cls)
    except Exception as exc:  # rclpy raises plain RuntimeError / TypeError on bad CDR
        raise BagError(None, f"cannot deserialize {msg.type_name} on {msg.topic} at {msg.stamp_ns} ns: "
                             f"{exc}") from None


def _qos_profiles_yaml(reliability: str, durability: str) -> str:
    """``offered_qos_profiles`` as rosbag2 (metadata v9) records one publisher's offered QoS.

    History and depth are not discoverable from the graph, so a recording writes them as
    ``unknown`` / 0; the player only uses reliability and durability.
    """
    profile = {
        "history": "unknown",
        "depth": 0,
        "reliability": reliability,
        "durability": durability,
        "deadline": dict(_INFINITE_DURATION),
        "lifespan": dict(_INFINITE_DURATION),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(_INFINITE_DURATION),
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([profile], sort_keys=False, default_flow_style=False).strip()


# --------------------------------------------------------------------------- writer
class _TailOverwritingStream:
    """A file the MCAP writer appends to, which can hold a provisional tail (summary, footer).

    :meth:`write_tail` writes bytes at the end and remembers where they start; the next
    :meth:`write` first truncates the file there, so the data section continues as if the
    tail had never been written, and :meth:`tell` reports that position meanwhile.
    """

    def __init__(self, stream) -> None:
        self._stream = stream
        self._tail_start: int | None = None

    def write_tail(self, *pieces) -> None:
        start = self.tell()
        self._drop_tail()
        for piece in pieces:
            self._stream.write(piece)
        self._tail_start = start

    def _drop_tail(self) -> None:
        if self._tail_start is not None:
            self._stream.seek(self._tail_start)
            self._stream.truncate()
            self._tail_start = None

    def write(self, data) -> int:
        if not len(data):  # the writer's empty record flushes must not drop the tail
            return 0
        self._drop_tail()
        return self._stream.write(data)

    def tell(self) -> int:
        return self._stream.tell() if self._tail_start is None else self._tail_start

    def flush(self) -> None:
        self._stream.flush()

    def close(self) -> None:
        self._stream.close()


@functools.lru_cache(maxsize=64)
def _parsed_qos(qos_yaml: str):
    """The QoS YAML of a topic, parsed once (metadata() is built at every complete flush)."""
    return yaml.safe_load(qos_yaml)


def _write_text_atomically(path: Path, text: str) -> None:
    partial = path.with_name(f".{path.name}.partial")
    partial.write_text(text, encoding="utf-8")
    os.replace(partial, path)


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    qos_yaml: str
    count: int = 0


class BagWriter:
    """Write rclpy messages (or raw CDR) to a rosbag2-compatible MCAP bag; a context manager.

    ``BagWriter("x.mcap")`` writes one file; ``BagWriter("x")`` a bag directory
    ``x/x_0.mcap`` + ``x/metadata.yaml``. An existing file of the same name is replaced.
    Topics are registered on first use (reliable, volatile) or explicitly with
    :meth:`register_topic` (e.g. transient-local for latched outputs).
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20, compression: str | None = "zstd",
                 canonical_cdr: bool = True) -> None:
        self.path = Path(path)
        self._canonical_cdr = canonical_cdr
        if compression not in _COMPRESSION:
            raise BagError(str(self.path), f"unknown compression {compression!r} (zstd, lz4 or None)")
        if self.path.suffix == ".mcap":
            self._directory: Path | None = None
            self.file_path = self.path
        else:
            self._directory = self.path
            self.file_path = self.path / f"{self.path.name}_0.mcap"
        try:
            self.file_path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = _TailOverwritingStream(open(self.file_path, "wb"))  # closed in close()
        except OSError as exc:
            raise BagError(str(self.file_path), f"cannot create bag: {exc.strerror or exc}") from None
        self._writer = McapWriter(self._stream, chunk_size=chunk_size, compression=_COMPRESSION[compression],
                                  enable_crcs=True)
        self._writer.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._closed = False
        self._chunk_index_bytes = bytearray()  # serialised chunk indexes of the interim summaries
        self._chunk_indexes_serialised = 0

    # ---------------------------------------------------------------- topics
    def register_topic(self, topic: str, type_name: str, *, reliability: str = "reliable",
                       durability: str = "volatile") -> None:
        """Declare a topic, its type and the QoS to record as offered (``transient_local`` for latched)."""
        self._check_open()
        type_name = normalize_type_name(type_name)
        existing = self._topics.get(topic)
        if existing is not None:
            if existing.type_name != type_name:
                raise BagError(str(self.file_path), f"topic {topic} already has type {existing.type_name}, "
                                                    f"not {type_name}")
            return
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(type_name, "ros2msg", message_definition(type_name).encode())
            self._schemas[type_name] = schema_id
        qos_yaml = _qos_profiles_yaml(reliability, durability)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=schema_id,
            metadata={"offered_qos_profiles": qos_yaml, "topic_type_hash": type_hash(type_name)})
        self._topics[topic] = _Topic(topic, type_name, channel_id, qos_yaml)

    # ---------------------------------------------------------------- messages
    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialise an rclpy message to CDR and write it at log time ``stamp_ns``.

        rclpy's serialiser leaves CDR alignment padding uninitialised (those bytes change
        from run to run), so unless the writer was made with ``canonical_cdr=False`` the
        bytes are re-encoded by ``rosbags``' CDR codec, which writes zero padding and is
        otherwise byte-identical: the same messages always give the same file.
        """
        from rclpy.serialization import serialize_message

        type_name = type_name_of(msg)
        data = serialize_message(msg)
        if self._canonical_cdr:
            data = canonical_cdr(data, type_name)
        self.write_serialized(topic, type_name, data, stamp_ns)

    def write_serialized(self, topic: str, type_name: str, data: bytes, stamp_ns: int) -> None:
        """Write already serialised CDR bytes of type ``type_name`` at log time ``stamp_ns``."""
        self._check_open()
        stamp_ns = int(stamp_ns)
        if stamp_ns < 0:
            raise BagError(str(self.file_path), f"negative stamp {stamp_ns} on {topic}")
        if topic not in self._topics:
            self.register_topic(topic, type_name)
        entry = self._topics[topic]
        if entry.type_name != normalize_type_name(type_name):
            raise BagError(str(self.file_path), f"topic {topic} has type {entry.type_name}, got {type_name}")
        entry.count += 1
        self._writer.add_message(channel_id=entry.channel_id, log_time=stamp_ns, publish_time=stamp_ns,
                                 sequence=entry.count, data=bytes(data))
        self._start_ns = stamp_ns if self._start_ns is None else min(self._start_ns, stamp_ns)
        self._end_ns = stamp_ns if self._end_ns is None else max(self._end_ns, stamp_ns)

    def flush(self, complete: bool = False) -> None:
        """End the current chunk and hand everything written so far to the operating system.

        Afterwards the file holds every message written so far in complete chunks, so it
        survives the process being killed (not a power loss: there is no ``fsync``).

        ``complete=False``: the file then ends after the last chunk, with no summary or
        footer; :func:`read_bag` with ``recover=True`` reads it, the strict reader and
        ``rosbags`` (which needs the footer) refuse it.

        ``complete=True``: the file is also made a **complete, valid rosbag2 MCAP** as of
        now: after the data it gets the ``rosbag2`` metadata record, ``DataEnd``, a summary
        section (schemas, channels, statistics, chunk and metadata indexes, summary offsets)
        and the footer, exactly what :meth:`close` would write. Nothing is written after
        it until the next chunk ends (messages wait in memory in the chunk being built), and
        then the writer goes back to the end of the data and overwrites that tail. A process
        killed at any moment therefore leaves the file complete as of its last flush
        (strict reader, ``rosbags``, ``ros2 bag``, Foxglove), except while a chunk is being
        written: then it is unfinished and ``recover=True`` reads every message up to the
        last complete chunk. The chunk indexes are serialised once each and kept, so a flush
        costs O(new chunks) of Python work plus writing the summary bytes (measured, 8 topics:
        1.5 ms per flush at the start, 2.8 ms after 7200 chunks, i.e. an hour of flushes every
        0.5 s).
        """
        self._check_open()
        end_chunk = getattr(self._writer, "flush", None) or getattr(self._writer, "_Writer__finalize_chunk", None)
        if end_chunk is None:
            raise BagError(str(self.file_path), "this mcap version has no way to end a chunk early")
        end_chunk()
        if complete:
            self._write_interim_summary()
        self._stream.flush()

    def _write_interim_summary(self) -> None:
        """Metadata, DataEnd, summary and footer after the data (:meth:`flush`), to be overwritten later."""
        writer = self._writer
        try:  # mcap-python keeps these privately; checked so that a renamed attribute fails loudly
            schemas = writer._Writer__schemas
            channels = writer._Writer__channels
            statistics = writer._Writer__statistics
            chunk_indexes = writer._Writer__chunk_indices
            metadata_indexes = writer._Writer__metadata_indexes
        except AttributeError as exc:
            raise BagError(str(self.file_path), f"this mcap version hides its summary state ({exc})") from None
        data_end = self._stream.tell()
        records = RecordBuilder()
        Metadata(name="rosbag2", metadata=self._rosbag2_metadata()).write(records)
        interim_metadata = MetadataIndex(offset=data_end, length=records.count, name="rosbag2")
        DataEnd(data_section_crc=0).write(records)  # the writer computes no data-section CRC
        summary_start = data_end + records.count
        for index in chunk_indexes[self._chunk_indexes_serialised:]:
            one = RecordBuilder()
            index.write(one)
            self._chunk_index_bytes += one.end()
        self._chunk_indexes_serialised = len(chunk_indexes)

        # the summary in three pieces, so the (growing) chunk index section is written without a copy
        head, tail = RecordBuilder(), RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, start: int, length: int) -> None:
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=length))

        for opcode, items in ((Opcode.SCHEMA, schemas.values()), (Opcode.CHANNEL, channels.values())):
            start = head.count
            for item in items:
                item.write(head)
            group(opcode, start, head.count - start)
        interim_statistics = copy.copy(statistics)
        interim_statistics.metadata_count += 1
        interim_statistics.channel_message_counts = dict(statistics.channel_message_counts)
        start = head.count
        interim_statistics.write(head)
        group(Opcode.STATISTICS, start, head.count - start)
        chunk_section = memoryview(self._chunk_index_bytes)
        group(Opcode.CHUNK_INDEX, head.count, len(chunk_section))
        after_chunks = head.count + len(chunk_section)
        for index in (*metadata_indexes, interim_metadata):
            index.write(tail)
        group(Opcode.METADATA_INDEX, after_chunks, tail.count)
        summary_offset_start = summary_start + after_chunks + tail.count
        for offset in offsets:
            offset.write(tail)
        pieces = [head.end(), chunk_section, tail.end()]
        crc = 0
        for piece in pieces:
            crc = zlib.crc32(piece, crc)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        footer = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(footer)
        self._stream.write_tail(records.end(), *pieces, footer.end() + MCAP_MAGIC)
        if self._directory is not None:
            dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
            _write_text_atomically(self._directory / "metadata.yaml",
                                   yaml.dump({"rosbag2_bagfile_information": self.metadata()}, Dumper=dumper,
                                             sort_keys=False))

    def _rosbag2_metadata(self) -> dict[str, str]:
        # libyaml's emitter when present: the pure-Python one costs ~35 ms per flush for 8 topics
        dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
        return {"serialized_metadata": yaml.dump(self.metadata(), Dumper=dumper, sort_keys=False)}

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP Metadata record ``name`` of string key/values (e.g. how the bag was made)."""
        self._check_open()
        if name == "rosbag2":
            raise BagError(str(self.file_path), "metadata name 'rosbag2' is reserved for the bag's own metadata")
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # ---------------------------------------------------------------- closing
    @property
    def message_count(self) -> int:
        return sum(t.count for t in self._topics.values())

    def metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping (``metadata.yaml``) of what was written so far."""
        start = self._start_ns or 0
        duration = 0 if self._start_ns is None else self._end_ns - self._start_ns
        name = self.file_path.name
        return {
            "version": ROSBAG2_METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t.name,
                        "type": t.type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": _parsed_qos(t.qos_yaml),
                        "type_description_hash": type_hash(t.type_name),
                    },
                    "message_count": t.count,
                }
                for t in self._topics.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": self.message_count}],
            "custom_data": None,
            "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        """Write the rosbag2 metadata record and mcap's summary; for a directory, ``metadata.yaml``."""
        if self._closed:
            return
        self._closed = True
        info = self.metadata()
        self._writer.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)})
        self._writer.finish()
        self._stream.close()
        if self._directory is not None:
            text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
            _write_text_atomically(self._directory / "metadata.yaml", text)

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(str(self.file_path), "bag writer already closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        # finish even after an error: the messages written so far stay readable
        self.close()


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


def bag_topics(path: str | Path) -> dict[str, str]:
    """``topic -> pkg/msg/Type`` of every usable channel in a (finished) bag, in channel order."""
    return inspect_bag(path).topics()
