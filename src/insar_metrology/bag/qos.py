"""
QoS as the bag stores it (rosbags' :class:`~rosbags.interfaces.Qos`), and the recorder's QoS
adaptation, in plain numbers (no rclpy here; ``nodes/recorder.py`` converts at its boundary).

The integer values of the policies are rmw's, which rclpy's enums and rosbags' enums share
(reliability: 1 reliable, 2 best effort; durability: 1 transient local, 2 volatile; ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

__all__ = ['qos_from_rmw', 'SubscriptionQos', 'adapt_to_publishers', 'INFINITE_NS']

INFINITE_NS = 2**63 - 1   # rmw's infinite duration {9223372036 s, 854775807 ns}


def _time(ns: int) -> QosTime:
    ns = int(ns)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def qos_from_rmw(*, history: int, depth: int, reliability: int, durability: int,
                 deadline_ns: int, lifespan_ns: int, liveliness: int,
                 liveliness_lease_duration_ns: int,
                 avoid_ros_namespace_conventions: bool = False) -> Qos:
    """A rosbags ``Qos`` from rmw policy values and durations [ns]."""
    return Qos(QosHistory(int(history)), int(depth), QosReliability(int(reliability)),
               QosDurability(int(durability)), _time(deadline_ns), _time(lifespan_ns),
               QosLiveliness(int(liveliness)), _time(liveliness_lease_duration_ns),
               bool(avoid_ros_namespace_conventions))


@dataclass(frozen=True)
class SubscriptionQos:
    """What the recorder requests: keep-last ``depth``, and the two adapted policies."""

    depth: int
    reliable: bool                # RELIABLE if True, else BEST_EFFORT
    transient_local: bool         # TRANSIENT_LOCAL if True, else VOLATILE


def adapt_to_publishers(offered: Sequence[Qos], depth: int) -> SubscriptionQos:
    """
    The subscription QoS ``ros2 bag record`` would pick for these publishers.

    Reliable only if every publisher is reliable (a reliable reader does not match a
    best-effort writer), transient local only if every publisher is transient local;
    with no publisher known, reliable and volatile.
    """
    if not offered:
        return SubscriptionQos(depth, True, False)
    reliable = all(q.reliability == QosReliability.RELIABLE for q in offered)
    transient = all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    return SubscriptionQos(depth, reliable, transient)
