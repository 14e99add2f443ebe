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
- ``geometry_msgs/PoseWithCovarianceStamped``: the pose's 7, then covariance[36] (n = 43);
- ``sensor_msgs/Imu`` (the star sensor's ``attitude/body``): orientation x, y, z, w,
  orientation_covariance[9], angular_velocity x, y, z and its covariance[9], linear_acceleration
  x, y, z and its covariance[9] (n = 37).

Encoding: the serialized payload rmw hands over (``rclpy.serialization.serialize_message``): a
4-byte encapsulation header (``00 01`` CDR little-endian or ``00 00`` big-endian, then 2 option
bytes), then plain CDR (XCDR1) with alignment counted from the end of that header: int32
``stamp.sec``, uint32 ``stamp.nanosec``, uint32 string length including the terminating NUL,
the UTF-8 bytes and the NUL, zero padding to a multiple of 8, the float64 values.  That is the
encoding of rmw_fastrtps and rmw_cyclonedds in Jazzy; :func:`decode` returns None for any other
encapsulation (XCDR2 for instance) and the caller falls back to rclpy's deserialiser.  The tests
check every byte against ``serialize_message``.

``rosgraph_msgs/Clock`` (sim_clock's ``/clock``: a ``Time`` alone) has :func:`encode_clock`.
``diagnostic_msgs/DiagnosticArray`` (strings and sequences, so no single ``struct`` call) has
:func:`encode_diagnostic_array` and :func:`decode_diagnostic_array`, under the same rules.
"""

from __future__ import annotations

import array
import struct
import sys
from collections.abc import Sequence

__all__ = ['CdrError', 'DIAGNOSTIC_ARRAY', 'Layout', 'POINT_STAMPED', 'POSE_STAMPED', 'POSE_WITH_COVARIANCE_STAMPED',
           'decode_diagnostic_array', 'encode_clock', 'encode_diagnostic_array']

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
IMU = Layout(37, 'sensor_msgs/msg/Imu')

_CLOCK_LE = struct.Struct('<4siI')              # encapsulation header, clock.sec, clock.nanosec


def encode_clock(t_ns: int) -> bytes:
    """
    The little-endian CDR payload of a ``rosgraph_msgs/Clock`` at ``t_ns`` [ns] (its one field, a
    ``builtin_interfaces/Time``: int32 sec, uint32 nanosec); :class:`CdrError` if the seconds do
    not fit int32.
    """
    sec, nanosec = divmod(int(t_ns), _NS)
    if not -2**31 <= sec < 2**31:
        raise CdrError(f'rosgraph_msgs/msg/Clock: clock.sec {sec} does not fit int32')
    return _CLOCK_LE.pack(b'\x00\x01\x00\x00', sec, nanosec)



# ---------------------------------------------------------------------------------------------
# diagnostic_msgs/msg/DiagnosticArray
#
# A Header, then ``DiagnosticStatus[] status``; a status is ``byte level`` (an octet: no
# alignment), ``string name``, ``string message``, ``string hardware_id``, ``KeyValue[] values``;
# a KeyValue is ``string key``, ``string value``.  Strings and sequence counts are uint32 on a
# multiple of 4 from the body start (the body starts at payload offset 4, so a multiple of 4 in
# the payload too); the padding bytes before them are zero here (Fast CDR leaves its own unset,
# nobody reads them).  A status's ``level`` follows the previous field's last byte directly, and
# the payload ends at the last field's last byte (no trailing padding).  The encoder appends
# every piece to one list joined once (the keys' pieces cached), the decoder reads every uint32
# from one array and every ASCII string as a slice of one latin-1 decoding.  One status of 50
# pairs (1661 bytes), measured here with timeit: encode 10 us against 74 us for building the
# rclpy message and serialize_message (38 us for serialize_message alone); decode 26 us against
# 76 us for deserialize_message.
# ---------------------------------------------------------------------------------------------

DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'

Status = tuple[int, str, str, str, Sequence[tuple[str, str]]]   # level, name, message, hardware_id, values
DecodedStatus = tuple[int, str, str, str, list[tuple[str, str]]]

_U32_LE = struct.Struct('<I').pack
_LEN = tuple(_U32_LE(n) for n in range(1024))  # the packed lengths of the strings of fewer than 1023 bytes
_STAMP_LE = struct.Struct('<4siI')             # encapsulation header, stamp.sec, stamp.nanosec
# the NUL and the zero padding after a string of n bytes (NUL included), indexed by n & 3
_NUL_PAD = (b'\x00', b'\x00' * 4, b'\x00' * 3, b'\x00' * 2)
# the level octet and the padding to the name's length, indexed by the misalignment m of the
# octet's offset, then by the level: an int 0..255, or the 1-byte bytes of rclpy's constants
# (DiagnosticStatus.OK == b'\x00'); anything else is not a key
_LEVEL = tuple({**{i: bytes((i,)) + b'\x00' * (-(m + 1) % 4) for i in range(256)},
                **{bytes((i,)): bytes((i,)) + b'\x00' * (-(m + 1) % 4) for i in range(256)}} for m in range(4))
_KEYS: dict[str, bytes] = {}                  # a KeyValue key's padded CDR string, by key
_KEYS_MAX = 4096                              # emptied when full: keys repeat, a flood of new ones does not grow it
_STATUS_MIN, _PAIR_MIN = 17, 8                # the fewest bytes one status / one KeyValue can take
_WORD = next(c for c in 'IL' if array.array(c).itemsize == 4)   # array typecode of a uint32
_NATIVE = {'little': _LE, 'big': _BE}[sys.byteorder]


class _InnerNul(Exception):
    """A string with a NUL character inside (internal to the DiagnosticArray codec)."""


def _key(key: str) -> bytes:
    """The CDR string of ``key`` with its padding to 4 bytes, from (and into) the key cache."""
    raw = key.encode()
    if 0 in raw:
        raise _InnerNul
    n = len(raw) + 1
    if len(_KEYS) >= _KEYS_MAX:
        _KEYS.clear()
    chunk = _KEYS[key] = _U32_LE(n) + raw + _NUL_PAD[n & 3]
    return chunk


def encode_diagnostic_array(t_ns: int, frame_id: str, statuses: Sequence[Status]) -> bytes:
    """
    The little-endian CDR payload of a ``DiagnosticArray`` stamped ``t_ns`` [ns] in ``frame_id``
    whose ``status`` are ``(level, name, message, hardware_id, values)`` with ``values`` a
    sequence of ``(key, value)`` strings and ``level`` an int 0..255 (OK 0, WARN 1, ERROR 2,
    STALE 3; rclpy's 1-byte ``DiagnosticStatus.OK``... are taken too).  Raises :class:`CdrError`
    naming the field if the stamp's seconds do not fit int32, a level is out of range, a string
    is not a str (or has a NUL character or lone surrogates), or a status or pair has the wrong
    shape.  The payload's padding bytes are zero.
    """
    sec, nanosec = divmod(int(t_ns), _NS)
    if not -2**31 <= sec < 2**31:
        raise CdrError(f'{DIAGNOSTIC_ARRAY}: header.stamp.sec {sec} does not fit int32')
    try:                                    # str.encode() is UTF-8; its errors are named below
        raw = frame_id.encode()
        if 0 in raw:                        # an int needle is a memchr: 30 ns, b'\x00' 250 ns
            raise _InnerNul
        n = len(raw) + 1
        parts = [_STAMP_LE.pack(b'\x00\x01\x00\x00', sec, nanosec), _U32_LE(n), raw, _NUL_PAD[n & 3],
                 _U32_LE(len(statuses))]
        append, keys, m = parts.append, _KEYS, 0    # m: misalignment of the next level octet
        for level, name, message, hardware_id, values in statuses:
            append(_LEVEL[m][level])
            for s in (name, message, hardware_id):
                raw = s.encode()
                if 0 in raw:
                    raise _InnerNul
                n = len(raw) + 1
                append(_U32_LE(n))
                append(raw)
                append(_NUL_PAD[n & 3])
            append(_U32_LE(len(values)))
            m = 0
            for key, value in values:
                try:
                    append(keys[key])
                except KeyError:
                    append(_key(key))
                raw = value.encode()
                if 0 in raw:
                    raise _InnerNul
                n = len(raw) + 1
                append(_LEN[n] if n < 1024 else _U32_LE(n))
                append(raw)
                append(_NUL_PAD[n & 3])
            if values:                      # a level octet or nothing follows the last value: no padding
                parts[-1] = b'\x00'
                m = n & 3
    except Exception as err:                # noqa: BLE001 - the slow walk below names the field
        _diagnose_encode(frame_id, statuses)
        raise CdrError(f'{DIAGNOSTIC_ARRAY}: cannot encode ({err!r})') from None
    return b''.join(parts)


def _check_string(s: object, field: str) -> None:
    if not isinstance(s, str):
        raise CdrError(f'{DIAGNOSTIC_ARRAY}: {field} is a {type(s).__name__}, not a str')
    try:
        s.encode()
    except UnicodeEncodeError:
        raise CdrError(f'{DIAGNOSTIC_ARRAY}: {field} is not encodable as UTF-8') from None
    if '\x00' in s:
        raise CdrError(f'{DIAGNOSTIC_ARRAY}: {field} has a NUL character (a CDR string cannot)')


def _diagnose_encode(frame_id: object, statuses: object) -> None:
    """Raise the :class:`CdrError` naming the first field :func:`encode_diagnostic_array` cannot write."""
    _check_string(frame_id, 'header.frame_id')
    if not isinstance(statuses, Sequence):
        raise CdrError(f'{DIAGNOSTIC_ARRAY}: status is a {type(statuses).__name__}, not a sequence')
    for i, status in enumerate(statuses):
        if not isinstance(status, Sequence) or len(status) != 5:
            raise CdrError(f'{DIAGNOSTIC_ARRAY}: status[{i}] is not (level, name, message, hardware_id, values)')
        level, *strings, values = status
        try:
            ok = level in _LEVEL[0]
        except TypeError:                   # unhashable
            ok = False
        if not ok:
            raise CdrError(f'{DIAGNOSTIC_ARRAY}: status[{i}].level {level!r} is not an octet 0..255')
        for s, name in zip(strings, ('name', 'message', 'hardware_id')):
            _check_string(s, f'status[{i}].{name}')
        if not isinstance(values, Sequence):
            raise CdrError(f'{DIAGNOSTIC_ARRAY}: status[{i}].values is a {type(values).__name__}, not a sequence')
        for j, pair in enumerate(values):
            if not isinstance(pair, Sequence) or len(pair) != 2:
                raise CdrError(f'{DIAGNOSTIC_ARRAY}: status[{i}].values[{j}] is not (key, value)')
            _check_string(pair[0], f'status[{i}].values[{j}].key')
            _check_string(pair[1], f'status[{i}].values[{j}].value')


class _Unterminated(Exception):
    """A string whose last byte is not NUL (internal to :func:`decode_diagnostic_array`)."""


class _TooMany(Exception):
    """A sequence count the remaining bytes cannot hold (internal to :func:`decode_diagnostic_array`)."""


def _utf8(raw: bytes) -> str:
    """The characters of a string's bytes (terminating NUL excluded) that are not NUL-free ASCII."""
    s = raw.decode()
    if '\x00' in s:                         # rclpy would cut the string there: not ours to guess
        raise _InnerNul
    return s


_FIELDS = ('a header', 'header.frame_id', 'status', 'status[{i}].level', 'status[{i}].name', 'status[{i}].message',
           'status[{i}].hardware_id', 'status[{i}].values', 'status[{i}].values[{j}].key',
           'status[{i}].values[{j}].value')


def decode_diagnostic_array(data: bytes | memoryview) -> tuple[int, str, list[DecodedStatus]] | None:
    """
    ``(t_ns, frame_id, statuses)`` of a ``DiagnosticArray`` CDR payload, little- or big-endian,
    with ``statuses`` a list of ``(level, name, message, hardware_id, values)`` (level an int,
    values a list of ``(key, value)``); None if the encapsulation is not plain CDR (the caller
    then deserialises it with rclpy).  Bytes after the last field are ignored.  Raises
    :class:`CdrError` naming the field (``status[0].values[3].key``) if the payload ends inside
    it, a string's length runs past the end, a string is not NUL-terminated, has a NUL inside or
    is not UTF-8, or a sequence count is more than the remaining bytes can hold.  A string of
    length 0 (no NUL) reads as '' as in Fast CDR.
    """
    if len(data) < _BODY:
        raise CdrError(f'{DIAGNOSTIC_ARRAY}: {len(data)} bytes, too short for the encapsulation header')
    kind = bytes(data[:2])
    if kind != _LE and kind != _BE:
        return None
    if type(data) is not bytes:
        data = bytes(data)
    size = len(data)
    words = array.array(_WORD, data[:size & -4])    # every uint32 is at a multiple of 4: words[p] is at 4p
    if kind != _NATIVE:
        words.byteswap()
    text = data.decode('latin-1')           # an ASCII string is its latin-1 slice; any other is decoded from bytes
    where = i = j = n = count = 0           # for the error message: field, status, pair, length, last count read
    p = e = 0                               # word index of the uint32 being read; end offset of the last field
    try:
        sec, nanosec, n = _HEAD['<' if kind == _LE else '>'].unpack_from(data, _BODY)
        where, p, e = 1, 3, 16 + n          # n = 0: data[15] is a byte of the zero length
        if data[e - 1]:
            raise _Unterminated
        frame_id = text[16:e - 1]
        if not frame_id.isascii() or '\x00' in frame_id:
            frame_id = _utf8(data[16:e - 1])
        where, p = 2, (e + 3) >> 2
        count, e = words[p], 4 * p + 4
        if count * _STATUS_MIN > size - e:
            raise _TooMany
        statuses = []
        for i in range(count):
            where = 3
            level = data[e]
            strings = []
            e += 1
            for where in (4, 5, 6):
                p = (e + 3) >> 2
                q = 4 * p + 4
                n = words[p]
                e = q + n
                if data[e - 1]:
                    raise _Unterminated
                s = text[q:e - 1]
                strings.append(s if s.isascii() and '\x00' not in s else _utf8(data[q:e - 1]))
            where, p = 7, (e + 3) >> 2
            count, e = words[p], 4 * p + 4
            if count * _PAIR_MIN > size - e:
                raise _TooMany
            values = []
            for j in range(count):          # the string reads are written out, not called: ~50 pairs a message
                where, p = 8, (e + 3) >> 2
                q = 4 * p + 4
                n = words[p]
                e = q + n
                if data[e - 1]:
                    raise _Unterminated
                key = text[q:e - 1]
                if not key.isascii() or '\x00' in key:
                    key = _utf8(data[q:e - 1])
                where, p = 9, (e + 3) >> 2
                q = 4 * p + 4
                n = words[p]
                e = q + n
                if data[e - 1]:
                    raise _Unterminated
                s = text[q:e - 1]
                values.append((key, s if s.isascii() and '\x00' not in s else _utf8(data[q:e - 1])))
            statuses.append((level, strings[0], strings[1], strings[2], values))
    except (struct.error, IndexError, UnicodeDecodeError, _Unterminated, _InnerNul, _TooMany) as err:
        raise _decode_error(err, size, where, i, j, n, count, e if where == 3 else 4 * p) from None
    return sec * _NS + nanosec, frame_id, statuses


def _decode_error(err: Exception, size: int, where: int, i: int, j: int, n: int, count: int, at: int) -> CdrError:
    """The :class:`CdrError` of :func:`decode_diagnostic_array`'s ``err`` in field ``where`` at offset ``at``."""
    field = _FIELDS[where].format(i=i, j=j)
    if isinstance(err, _Unterminated):
        problem = f'{field} is not NUL-terminated'
    elif isinstance(err, _InnerNul):
        problem = f'{field} has a NUL before its end'
    elif isinstance(err, UnicodeDecodeError):
        problem = f'{field} is not UTF-8'
    elif isinstance(err, _TooMany):
        problem = f'{field} has {count} elements, more than the {size - at - 4} bytes after its count can hold'
    elif where in (1, 4, 5, 6, 8, 9) and at + 4 <= size:
        problem = f'{field} of {n} bytes (NUL included) runs past the end at {size} bytes'
    else:
        problem = f'{size} bytes, too short for {field}'
    return CdrError(f'{DIAGNOSTIC_ARRAY}: {problem}')
