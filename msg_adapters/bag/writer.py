"""rosbag2-compatible MCAP writer (:class:`BagWriter`); the format is described in :mod:`msg_adapters.bag`."""

from __future__ import annotations

import copy
import functools
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import DataEnd, Footer, Metadata, MetadataIndex, SummaryOffset
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from msg_adapters.bag.types import (
    LIBRARY,
    MCAP_MAGIC,
    ROS_DISTRO,
    ROSBAG2_METADATA_VERSION,
    canonical_cdr,
    message_definition,
    normalize_type_name,
    type_hash,
    type_name_of,
)
from pgo_chordal.core.errors import BagError

# rosbag2 writes "infinite" durations (deadline, lifespan, lease) as RMW_DURATION_INFINITE split in sec/nsec
_INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE,
                "none": CompressionType.NONE, "": CompressionType.NONE}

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
