"""
Decoding recorded messages without ROS: rosbags' ROS 2 Jazzy type store turns the CDR bytes of a
:class:`~insar_metrology.bag.read.BagMessage` into a message object with the ROS field names
(``header.stamp.sec``, ``pose.position.x``, ``pose.covariance`` as a float64 array,
``status[i].values[k].key``), which :mod:`insar_metrology.core.messages` reads exactly like an
rclpy message.  Plain CDR (little- or big-endian, what rmw_fastrtps and rmw_cyclonedds write in
Jazzy) only; any other encapsulation is an error that names the topic.
"""

from __future__ import annotations

from functools import lru_cache

from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from insar_metrology.bag.errors import BagError
from insar_metrology.bag.read import BagMessage

__all__ = ['decode_message', 'jazzy_typestore']


@lru_cache(maxsize=1)
def jazzy_typestore() -> Typestore:
    """rosbags' built-in ROS 2 Jazzy type store (built once)."""
    return get_typestore(Stores.ROS2_JAZZY)


def decode_message(message: BagMessage) -> object:
    """
    The message object of ``message`` (decoded by its own ``msgtype``).

    :raises BagError: the type is not a Jazzy type rosbags knows, or the bytes are not a plain-CDR
        message of that type (the error names the topic, the type and the receive time).
    """
    store = jazzy_typestore()
    if message.msgtype not in store.fielddefs:
        raise BagError(f'{message.topic}: message type {message.msgtype!r} is not one of the ROS 2 '
                       "Jazzy types rosbags knows; cannot decode it")
    try:
        return store.deserialize_cdr(message.data, message.msgtype)
    except SerdeError as err:
        raise BagError(f'{message.topic}: cannot decode the {message.msgtype} received at '
                       f'{message.stamp_ns} ns ({bytes(message.data[:4]).hex()} encapsulation): '
                       f'{err}') from None
