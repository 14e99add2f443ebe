"""
Subscriptions that say who published each message: the publisher GID of every sample.

Jazzy's rclpy hands a callback the message and (with a two-argument callback, and only in the
SingleThreadedExecutor: the EventsExecutor of these wheels fails on it) a ``MessageInfo`` dict
without the publisher's GID, although rcl has it (``rmw_message_info_t.publisher_gid``).
:class:`AttributedSubscription` is a subscription wrapped in a :class:`rclpy.waitable.Waitable`,
so both executors wait on it as on any subscription, and it takes the serialized samples itself
with ``rcl_take_serialized_message`` (ctypes, on the rcl subscription rclpy created): the callback
gets ``(data: bytes, publisher_gid: bytes)``.  It is the node's one subscription on the topic
(the graph shows it as any other), with the same QoS and incompatible-QoS event as
``create_subscription`` would give it.

:func:`publisher_gid` is the GID of one of this process' own publishers (``rmw_get_gid_for_publisher``),
so a launcher can pin every node of its graph onto the publishers it created
(:mod:`insar_metrology.core.integrity`).  The GIDs are those of
``Node.get_publishers_info_by_topic`` (``endpoint_gid``), 16 bytes with rmw_fastrtps.

Structures: rcutils / rmw of ROS 2 Jazzy (``RMW_GID_STORAGE_SIZE`` 16).
"""

from __future__ import annotations

import ctypes
import weakref
from typing import Any, Callable

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.type_support import check_is_valid_msg_type
from rclpy.waitable import NumberOfEntities, Waitable

__all__ = ['AttributedSubscription', 'GID_SIZE', 'publisher_gid', 'gid_hex']

GID_SIZE = 16                    # RMW_GID_STORAGE_SIZE (Jazzy)
_TAKE_FAILED = 401               # RCL_RET_SUBSCRIPTION_TAKE_FAILED: nothing to take
_INITIAL_CAPACITY = 256          # [bytes] serialized buffer (grown by rmw as needed)


class _Allocator(ctypes.Structure):
    _fields_ = [('allocate', ctypes.c_void_p), ('deallocate', ctypes.c_void_p),
                ('reallocate', ctypes.c_void_p), ('zero_allocate', ctypes.c_void_p), ('state', ctypes.c_void_p)]


class _Uint8Array(ctypes.Structure):          # rcutils_uint8_array_t == rmw_serialized_message_t
    _fields_ = [('buffer', ctypes.POINTER(ctypes.c_uint8)), ('buffer_length', ctypes.c_size_t),
                ('buffer_capacity', ctypes.c_size_t), ('allocator', _Allocator)]


class _Gid(ctypes.Structure):
    _fields_ = [('implementation_identifier', ctypes.c_char_p), ('data', ctypes.c_uint8 * GID_SIZE)]


class _MessageInfo(ctypes.Structure):         # rmw_message_info_t
    _fields_ = [('source_timestamp', ctypes.c_int64), ('received_timestamp', ctypes.c_int64),
                ('publication_sequence_number', ctypes.c_uint64), ('reception_sequence_number', ctypes.c_uint64),
                ('publisher_gid', _Gid), ('from_intra_process', ctypes.c_bool)]


class _Libs:
    """The C functions, bound once (rclpy has loaded the libraries: dlopen finds them by soname)."""

    def __init__(self) -> None:
        rcl, rcutils = ctypes.CDLL('librcl.so'), ctypes.CDLL('librcutils.so')
        rmw = ctypes.CDLL('librmw_fastrtps_cpp.so')
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        rcutils.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(_Uint8Array), ctypes.c_size_t,
                                                     ctypes.POINTER(_Allocator)]
        rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_Uint8Array)]
        rcl.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Uint8Array),
                                                    ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
        rcl.rcl_publisher_get_rmw_handle.argtypes = [ctypes.c_void_p]
        rcl.rcl_publisher_get_rmw_handle.restype = ctypes.c_void_p
        rmw.rmw_get_gid_for_publisher.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Gid)]
        self.take = rcl.rcl_take_serialized_message
        self.init_array, self.fini_array = rcutils.rcutils_uint8_array_init, rcutils.rcutils_uint8_array_fini
        self.allocator = rcutils.rcutils_get_default_allocator
        self.rmw_handle, self.gid_for_publisher = rcl.rcl_publisher_get_rmw_handle, rmw.rmw_get_gid_for_publisher


_LIBS: _Libs | None = None


def _libs() -> _Libs:
    global _LIBS
    if _LIBS is None:
        _LIBS = _Libs()
    return _LIBS


def gid_hex(gid: bytes) -> str:
    """A GID as text (diagnostics): hex."""
    return bytes(gid).hex()


def publisher_gid(publisher: Any) -> bytes:
    """The GID of an rclpy ``Publisher`` of this process [16 bytes]."""
    libs, gid = _libs(), _Gid()
    with publisher.handle:
        ret = libs.gid_for_publisher(libs.rmw_handle(publisher.handle.pointer), ctypes.byref(gid))
    if ret != 0:
        raise RuntimeError(f'rmw_get_gid_for_publisher failed ({ret}) on {publisher.topic_name}')
    return bytes(gid.data)


class AttributedSubscription(Waitable):
    """
    A raw subscription whose callback gets ``(data, publisher_gid)`` (module docstring).

    :param max_take: most samples taken per wake-up (the rest at the next one).
    """

    def __init__(self, node: Node, msg_type: Any, topic: str, qos: QoSProfile,
                 callback: Callable[[bytes, bytes], None],
                 event_callbacks: SubscriptionEventCallbacks | None = None, max_take: int = 64) -> None:
        super().__init__(node.default_callback_group)
        self._libs = _libs()
        self._node = weakref.ref(node)           # the node owns this waitable, not the other way round
        self.topic, self.callback, self.max_take = topic, callback, int(max_take)
        check_is_valid_msg_type(msg_type)          # imports the type support
        with node.handle:
            self.handle = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())
        self._buf = _Uint8Array()
        alloc = self._libs.allocator()
        if self._libs.init_array(ctypes.byref(self._buf), _INITIAL_CAPACITY, ctypes.byref(alloc)) != 0:
            raise RuntimeError(f'{topic}: cannot allocate the serialized-message buffer')
        self._info = _MessageInfo()
        self._buf_ref, self._info_ref = ctypes.byref(self._buf), ctypes.byref(self._info)
        self._take = self._libs.take
        self._index: int | None = None
        self._destroyed = False
        self.event_handlers = (event_callbacks or SubscriptionEventCallbacks()).create_event_handlers(
            node.default_callback_group, self.handle, topic)
        node.add_waitable(self)
        for handler in self.event_handlers:
            node.add_waitable(handler)

    def __enter__(self) -> None:
        self.handle.__enter__()

    def __exit__(self, t: Any, v: Any, tb: Any) -> None:
        self.handle.__exit__(t, v, tb)

    def get_publisher_count(self) -> int:
        """Publishers matched to this subscription."""
        with self.handle:
            return self.handle.get_publisher_count()

    def is_ready(self, wait_set: Any) -> bool:
        return self._index is not None and wait_set.is_ready('subscription', self._index)

    def take_data(self) -> list[tuple[bytes, bytes]]:
        """
        Every sample waiting, at most ``max_take``: ``[(data, publisher_gid)]``.  All of them: a
        wait-set executor serves each ready waitable once per cycle, so taking one would let a
        topic with two publishers fall behind by one sample per cycle (the EventsExecutor wakes
        once per message: its later wake-ups then find nothing, one failed take each).
        """
        out = []
        buf, info = self._buf, self._info
        with self.handle:
            ptr = self.handle.pointer
            while len(out) < self.max_take:
                ret = self._take(ptr, self._buf_ref, self._info_ref, None)
                if ret == _TAKE_FAILED:
                    break
                if ret != 0:
                    raise RuntimeError(f'{self.topic}: rcl_take_serialized_message failed ({ret})')
                out.append((ctypes.string_at(buf.buffer, buf.buffer_length), bytes(info.publisher_gid.data)))
        return out

    async def execute(self, taken_data: list[tuple[bytes, bytes]]) -> None:
        for data, gid in taken_data or ():
            self.callback(data, gid)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_subs=1)

    def add_to_wait_set(self, wait_set: Any) -> None:
        self._index = wait_set.add_subscription(self.handle)

    def destroy(self) -> None:
        """Remove from the node and free (idempotent); call before ``node.destroy_node()``."""
        if self._destroyed:
            return
        self._destroyed = True
        node = self._node()
        waitables = list(node.waitables) if node is not None else []
        for handler in self.event_handlers:
            if handler in waitables:
                node.remove_waitable(handler)
            handler.destroy()
        if self in waitables:
            node.remove_waitable(self)
        self.handle.destroy_when_not_in_use()      # freed once no executor holds it
