"""
The CDR bytes of the graph's three measurement and estimate messages, packed and unpacked with
one ``struct`` call each, for the nodes' per-sample paths.

Why.  rclpy converts a received message into Python objects field by field, and a published one
back; for these small messages that is most of a node's time per sample (with cold caches, as
after every 50 ms idle at paper A's 20 Hz: 330 us to take a ``PointStamped`` as objects, 33 us
as bytes; 240 us against 65 us to publish a ``PoseWithCovarianceStamped``; measured here).  So
the nodes subscribe with ``raw=True`` and publish ``bytes``, and this module is the codec.  The
types and topics on the wire are unchanged: any ROS 2 node (or ``ros2 topic echo``) sees
ordinary ``geometry_msgs`` messages.

The three types have one shape: a ``std_msgs/Header`` followed by ``n`` float64 and nothing else
(fixed arrays have no length prefix):

- ``geometry_msgs/PointStamped``: point x, y, z (n = 3);
- ``geometry_msgs/PoseStamped``: position x, y, z, orientation x, y, z, w (n = 7);
- ``geometry_msgs/PoseWithCovarianceStamped``: the pose's 7, then covariance[36] (n = 43).

Encoding: the serialized payload rmw hands over (``rclpy.serialization.serialize_message``): a
4-byte encapsulation header (``00 01`` CDR little-endian or ``00 00`` big-endian, then 2 option
bytes), then plain CDR (XCDR1) with alignment counted from the end of that header: int32
``stamp.sec``, uint32 ``stamp.nanosec``, uint32 string length including the terminating NUL,
the UTF-8 bytes and the NUL, zero padding to a multiple of 8, the float64 values.  That is the
encoding of rmw_fastrtps and rmw_cyclonedds in Jazzy; :func:`decode` returns None for any other
encapsulation (XCDR2 for instance) and the caller falls back to rclpy's deserialiser.  The tests
check every byte against ``serialize_message``.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

__all__ = ['CdrError', 'Layout', 'POINT_STAMPED', 'POSE_STAMPED', 'POSE_WITH_COVARIANCE_STAMPED']

_LE, _BE = b'\x00\x01', b'\x00\x00'          # CDR_LE, CDR_BE encapsulation ids
_HEAD = {'<': struct.Struct('<iII'), '>': struct.Struct('>iII')}   # stamp.sec, stamp.nanosec, strlen
_BODY = 4                                     # the encapsulation header precedes the CDR body
_NS = 1_000_000_000


class CdrError(ValueError):
    """Bytes that are not a well-formed message of the layout: the message says which field."""


def _values_at(strlen: int) -> int:
    """Offset in the payload of the first float64 after a frame_id of ``strlen`` bytes (NUL included)."""
    end = 12 + strlen                         # body offset after sec, nanosec, length, characters
    return _BODY + end + (-end) % 8


class Layout:
    """
    A ``Header`` + ``n`` float64 message type.

    :param n: number of float64 after the header.  :param type_name: for error messages.
    """

    def __init__(self, n: int, type_name: str) -> None:
        self.n = n
        self.type_name = type_name
        self._values = {o: struct.Struct(f'{o}{n}d') for o in '<>'}
        self._encoders: dict[str, tuple[struct.Struct, bytes]] = {}

    def encode(self, t_ns: int, frame_id: str, values: Sequence[float]) -> bytes:
        """
        The little-endian CDR payload of a message stamped ``t_ns`` [ns] in ``frame_id`` with
        ``values`` (``n`` floats); raises :class:`CdrError` if the stamp's seconds do not fit
        int32 or the number of values is wrong.
        """
        cached = self._encoders.get(frame_id)          # one Struct per frame (the graph has three)
        if cached is None:
            raw = frame_id.encode('utf-8') + b'\x00'
            pad = _values_at(len(raw)) - _BODY - 12 - len(raw)
            cached = self._encoders[frame_id] = (struct.Struct(f'<4siII{len(raw)}s{pad}x{self.n}d'), raw)
        fmt, raw = cached
        sec, nanosec = divmod(int(t_ns), _NS)
        try:
            return fmt.pack(b'\x00\x01\x00\x00', sec, nanosec, len(raw), raw, *values)
        except struct.error as err:
            if not -2**31 <= sec < 2**31:
                raise CdrError(f'{self.type_name}: header.stamp.sec {sec} does not fit int32') from None
            raise CdrError(f'{self.type_name}: {err} (expected {self.n} float values)') from None

    def decode(self, data: bytes | memoryview) -> tuple[int, str, tuple[float, ...]] | None:
        """
        ``(t_ns, frame_id, values)`` of a CDR payload, or None if its encapsulation is not plain
        CDR (the caller then deserialises it with rclpy); raises :class:`CdrError` if it is
        truncated or its ``frame_id`` is not NUL-terminated UTF-8.
        """
        kind = bytes(data[:2])
        if kind == _LE:
            order = '<'
        elif kind == _BE:
            order = '>'
        else:
            return None
        if len(data) < _BODY + 12:
            raise CdrError(f'{self.type_name}: {len(data)} bytes, too short for a header')
        sec, nanosec, strlen = _HEAD[order].unpack_from(data, _BODY)
        at = _values_at(strlen)
        if len(data) < at + 8 * self.n:
            raise CdrError(f'{self.type_name}: {len(data)} bytes, too short for a header.frame_id of '
                           f'{strlen} bytes and {self.n} float64')
        if strlen:
            if data[_BODY + 12 + strlen - 1] != 0:
                raise CdrError(f'{self.type_name}: header.frame_id is not NUL-terminated')
            try:
                frame_id = bytes(data[_BODY + 12:_BODY + 11 + strlen]).decode('utf-8')
            except UnicodeDecodeError:
                raise CdrError(f'{self.type_name}: header.frame_id is not UTF-8') from None
        else:
            frame_id = ''
        return sec * _NS + nanosec, frame_id, self._values[order].unpack_from(data, at)


POINT_STAMPED = Layout(3, 'geometry_msgs/msg/PointStamped')
POSE_STAMPED = Layout(7, 'geometry_msgs/msg/PoseStamped')
POSE_WITH_COVARIANCE_STAMPED = Layout(43, 'geometry_msgs/msg/PoseWithCovarianceStamped')
