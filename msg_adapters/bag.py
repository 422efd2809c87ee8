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
:func:`deserialize` turns one into an rclpy message object. A missing, truncated,
corrupt or unsupported bag raises :class:`~pgo_chordal.errors.BagError` naming the file.
"""

from __future__ import annotations

import functools
import importlib
import io
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from pgo_chordal import __version__ as _PGO_VERSION
from pgo_chordal.errors import BagError

__all__ = [
    "BagMessage",
    "BagWriter",
    "bag_topics",
    "canonical_cdr",
    "deserialize",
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
# errors the mcap reader raises on damaged input (it has no single base class for them)
_READ_ERRORS = (McapError, CRCValidationError, struct.error, zlib.error, EOFError, ValueError, KeyError,
                IndexError, UnicodeDecodeError, MemoryError, OSError)


@dataclass(frozen=True)
class BagMessage:
    """One message of a bag: topic, type ``pkg/msg/Type``, log time (ns) and its CDR bytes."""

    topic: str
    type_name: str
    stamp_ns: int
    data: bytes


# --------------------------------------------------------------------------- message types
def normalize_type_name(type_name: str) -> str:
    """``pkg/msg/Type`` from ``pkg/msg/Type`` or ``pkg/Type``."""
    parts = type_name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(None, f"not a ROS 2 message type name: {type_name!r} (expected pkg/msg/Type)")
    return "/".join(parts)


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


@functools.cache
def message_class(type_name: str) -> type:
    """The rclpy message class of ``pkg/msg/Type`` (imported from ``pkg.msg``)."""
    package, interface, name = normalize_type_name(type_name).split("/")
    try:
        return getattr(importlib.import_module(f"{package}.{interface}"), name)
    except (ImportError, AttributeError) as exc:
        raise BagError(None, f"cannot import message type {type_name}: {exc}") from None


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
            self._stream = open(self.file_path, "wb")  # closed in close()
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

    def flush(self) -> None:
        """End the current chunk and hand everything written so far to the operating system.

        Afterwards the file holds every message written so far in complete chunks, so it
        survives the process being killed: :func:`read_bag` with ``recover=True`` reads
        it (an unfinished file has no summary or footer, so the strict reader refuses it).
        mcap-python's ``Writer`` has no public way to end a chunk early, hence the call of
        its private ``__finalize_chunk`` (checked to exist, so a renamed method fails loudly).
        """
        self._check_open()
        finalize_chunk = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize_chunk is None:
            raise BagError(str(self.file_path), "this mcap version has no way to end a chunk early")
        finalize_chunk()
        self._stream.flush()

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
                        "offered_qos_profiles": yaml.safe_load(t.qos_yaml),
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
            (self._directory / "metadata.yaml").write_text(text, encoding="utf-8")

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(str(self.file_path), "bag writer already closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        # finish even after an error: the messages written so far stay readable
        self.close()


# --------------------------------------------------------------------------- reader
def _bag_files(path: Path) -> list[Path]:
    """The MCAP files of a bag: the file itself, or those a bag directory's metadata.yaml lists."""
    if not path.exists():
        raise BagError(str(path), "no such bag (file or directory)")
    if path.is_file():
        return [path]
    meta_path = path / "metadata.yaml"
    if not meta_path.is_file():
        raise BagError(str(path), "bag directory has no metadata.yaml")
    try:
        meta = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
        info = meta["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "")
        files = list(info["relative_file_paths"])
        compression_mode = info.get("compression_mode") or ""
    except (yaml.YAMLError, OSError, KeyError, TypeError, AttributeError) as exc:
        raise BagError(str(meta_path), f"unreadable rosbag2 metadata: {exc!r}") from None
    if storage != "mcap":
        raise BagError(str(meta_path), f"storage {storage!r} is not supported (only mcap)")
    if compression_mode:
        raise BagError(str(meta_path), f"compression mode {compression_mode!r} is not supported "
                                       "(MCAP chunk compression is)")
    if not files:
        raise BagError(str(meta_path), "metadata.yaml lists no files")
    return [path / f for f in files]


def _open_complete(file: Path) -> tuple[io.BufferedReader, SeekingReader]:
    """Open a finished MCAP file: magic at both ends, a footer and a summary; else :class:`BagError`."""
    try:
        stream = open(file, "rb")  # the caller closes it
    except OSError as exc:
        raise BagError(str(file), f"cannot open: {exc.strerror or exc}") from None
    try:
        head = stream.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise BagError(str(file), "not an MCAP file (bad magic)")
        size = stream.seek(0, io.SEEK_END)
        tail = b""
        if size >= 2 * len(MCAP_MAGIC) + _FOOTER_RECORD_SIZE:
            stream.seek(-len(MCAP_MAGIC), io.SEEK_END)
            tail = stream.read()
        if tail != MCAP_MAGIC:
            raise BagError(str(file), "truncated or unfinished MCAP file (no closing magic): "
                                      "the writer did not close it; read_bag(..., recover=True) reads "
                                      "its complete chunks")
        stream.seek(0)
        reader = SeekingReader(stream, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None:
            raise BagError(str(file), "MCAP file has no summary section")
    except BagError:
        stream.close()
        raise
    except _READ_ERRORS as exc:
        stream.close()
        raise BagError(str(file), f"corrupt MCAP file: {exc!r}") from None
    return stream, reader


def _messages_of(file: Path, topics: frozenset[str] | None, recover: bool) -> Iterator[BagMessage]:
    if recover:
        yield from _recovered_messages_of(file, topics)
        return
    stream, reader = _open_complete(file)
    with stream:
        try:
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                yield _bag_message(file, schema, channel, message)
        except _READ_ERRORS as exc:
            raise BagError(str(file), f"corrupt MCAP data: {exc!r}") from None


def _recovered_messages_of(file: Path, topics: frozenset[str] | None) -> Iterator[BagMessage]:
    """Messages of every complete chunk, in file order, up to the first damaged or missing byte."""
    try:
        stream = open(file, "rb")
    except OSError as exc:
        raise BagError(str(file), f"cannot open: {exc.strerror or exc}") from None
    with stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise BagError(str(file), "not an MCAP file (bad magic)")
        stream.seek(0)
        reader = NonSeekingReader(stream, validate_crcs=True)
        try:
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
                yield _bag_message(file, schema, channel, message)
        except _READ_ERRORS:
            return  # the tail of a killed writer's file: everything before it was yielded


def _bag_message(file: Path, schema, channel, message) -> BagMessage:
    if channel.message_encoding != "cdr":
        raise BagError(str(file), f"topic {channel.topic} has message encoding {channel.message_encoding!r}, "
                                  "not cdr")
    if schema is None:
        raise BagError(str(file), f"topic {channel.topic} has no schema (message type unknown)")
    return BagMessage(channel.topic, normalize_type_name(schema.name), int(message.log_time), bytes(message.data))


def read_bag(path: str | Path, topics: Iterable[str] | None = None, *, recover: bool = False
             ) -> Iterator[BagMessage]:
    """The messages of a bag (a ``.mcap`` file or a rosbag2 bag directory), in log-time order per file.

    ``topics`` keeps only those topics. The bag's files are checked when this is called
    (missing, not MCAP, truncated, unfinished: :class:`BagError` naming the file); damage
    inside a chunk is raised when iteration reaches it. ``recover=True`` reads a file a
    killed writer left unfinished: the messages of its complete chunks, in file order.
    """
    files = _bag_files(Path(path))
    selected = None if topics is None else frozenset([topics] if isinstance(topics, str) else topics)
    if not recover:
        for file in files:
            _open_complete(file)[0].close()

    def generate() -> Iterator[BagMessage]:
        for file in files:
            yield from _messages_of(file, selected, recover)

    return generate()


def bag_topics(path: str | Path) -> dict[str, str]:
    """``topic -> pkg/msg/Type`` of every channel in a (finished) bag, in channel order."""
    out: dict[str, str] = {}
    for file in _bag_files(Path(path)):
        stream, reader = _open_complete(file)
        with stream:
            summary = reader.get_summary()
            for channel in summary.channels.values():
                schema = summary.schemas.get(channel.schema_id)
                if schema is not None:
                    out.setdefault(channel.topic, normalize_type_name(schema.name))
    return out
