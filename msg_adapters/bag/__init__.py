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

from msg_adapters.bag.reader import (
    BagInspection,
    BagSkippedChannelWarning,
    ChannelInfo,
    bag_metadata,
    bag_topics,
    inspect_bag,
    read_bag,
)
from msg_adapters.bag.types import (
    BagMessage,
    canonical_cdr,
    deserialize,
    message_class,
    message_definition,
    normalize_type_name,
    type_hash,
    type_name_of,
)
from msg_adapters.bag.writer import BagWriter

__all__ = [
    "BagMessage",
    "BagWriter",
    "BagInspection",
    "BagSkippedChannelWarning",
    "ChannelInfo",
    "bag_metadata",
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
