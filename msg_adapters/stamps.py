"""``builtin_interfaces/Time`` <-> integer nanoseconds.

Stamps travel through the library as Python ``int`` nanoseconds since the epoch
(exact, unlike float seconds, which lose nanoseconds beyond ~2**53 ns ~ 104 days).
"""

from __future__ import annotations

from builtin_interfaces.msg import Time

__all__ = ["NS_PER_S", "ns_to_stamp", "stamp_to_ns"]

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Time) -> int:
    """``sec * 1e9 + nanosec`` as an exact integer."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """The ``Time`` of integer nanoseconds; ``nanosec`` is always in ``[0, 1e9)`` (floor division)."""
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)
