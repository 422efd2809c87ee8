"""rosbag2 bags: message type names, definitions, hashes, classes and CDR (shared by the writer and the reader)."""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import re
from dataclasses import dataclass
from typing import Any

from pgo_chordal import __version__ as _PGO_VERSION
from pgo_chordal.core.errors import BagError

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG2_METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
LIBRARY = f"pgo_chordal/{_PGO_VERSION} mcap-python"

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
