"""
One source for a parameter's range: the range written in the error message, the one in the ROS
descriptor (its text and its FloatingPointRange / IntegerRange) and the one enforced agree, for
every scenario key, walked on the descriptors a real rclpy node declares.
"""

from __future__ import annotations

import math

import pytest

from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.configtools import (ConfigError, accepted_bounds, field_specs,
                                              range_text, replace_path)

BASE = ScenarioConfig()


def range_error(name: str, value: float | int) -> str:
    """The out-of-range message for ``name = value`` ('' if the range check accepts it)."""
    try:
        replace_path(BASE, name, value, source='t')
    except ConfigError as err:
        return str(err) if 'out of range' in str(err) else ''
    return ''


def outward(value: float | int, kind: type, up: bool) -> float | int:
    if kind is int:
        return int(value) + (1 if up else -1)
    return math.nextafter(float(value), math.inf if up else -math.inf)


def test_range_text_and_bounds_reference_values():
    meta = {'range': (0.5, 1.0), 'hi_open': True}
    assert range_text(meta) == '[0.5, 1.0)'
    assert accepted_bounds(meta, float) == (0.5, 0.9999999999999999)
    meta = {'range': (0.0, 10.0), 'lo_open': True}
    assert range_text(meta) == '(0.0, 10.0]' and accepted_bounds(meta, float) == (5e-324, 10.0)
    assert accepted_bounds({'range': (0, 5), 'lo_open': True, 'hi_open': True}, int) == (1, 4)
    assert accepted_bounds({'range': (1, None)}, int) == (1, None)
    assert range_text({}) == '' and accepted_bounds({}, float) == (None, None)


def test_gate_probability_accepts_its_described_range():
    """The issue's case: described [0.5, 1.0] and then 1.0 refused. Now described [0.5, 1.0)."""
    assert range_error('filter.gate_probability', 1.0) == (
        't: filter.gate_probability: value 1.0 is out of range [0.5, 1.0)')
    assert not range_error('filter.gate_probability', 0.5)
    assert not range_error('filter.gate_probability', math.nextafter(1.0, 0.0))


@pytest.fixture(scope='module')
def declared():
    """A real rclpy node with every scenario parameter declared (``declare_scenario``)."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.context import Context
    from rclpy.node import Node

    from insar_metrology.nodes.params import declare_scenario

    ctx = Context()
    rclpy.init(context=ctx, args=[])
    node = Node('range_walk', context=ctx)
    declare_scenario(node)
    yield node, ctx
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def test_every_descriptor_states_the_range_that_is_enforced(declared):
    node, _ = declared
    walked = 0
    for name, tp, _, meta in field_specs(ScenarioConfig):
        desc = node.describe_parameter(name)
        ros_ranges = list(desc.floating_point_range) + list(desc.integer_range)
        text = range_text(meta)
        if not text:
            assert not ros_ranges and 'range' not in desc.description, name
            continue
        assert desc.description.endswith(f'; range {text}'), (name, desc.description)
        if tp not in (float, int):               # tuples: ROS ranges are scalar, the text says it
            assert not ros_ranges, name
            continue
        walked += 1
        lo, hi = meta['range']
        ends = ((lo, meta.get('lo_open'), False), (hi, meta.get('hi_open'), True))
        for bound, is_open, up in ends:
            if bound is None or not math.isfinite(bound):
                continue
            # the described bound: accepted iff closed; one step outside: refused, range named
            assert bool(range_error(name, tp(bound))) == bool(is_open), (name, bound)
            message = range_error(name, outward(bound, tp, up))
            assert message.endswith(f'is out of range {text}'), (name, message)
        if ros_ranges:                           # the ROS range: exactly the accepted values
            (r,) = ros_ranges
            assert (r.from_value, r.to_value) == accepted_bounds(meta, tp), name
            assert not range_error(name, r.from_value) and not range_error(name, r.to_value)
            assert range_error(name, outward(r.from_value, tp, False)), name
            assert range_error(name, outward(r.to_value, tp, True)), name
    assert walked >= 20


def test_a_node_refuses_the_open_bound_naming_the_described_range():
    rclpy = pytest.importorskip('rclpy')
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from insar_metrology.nodes.params import ParameterError, declare_scenario

    ctx = Context()
    rclpy.init(context=ctx, args=[])
    try:
        for value, ok in ((1.0, False), (math.nextafter(1.0, 0.0), True), (0.5, True)):
            node = Node('gate', context=ctx, parameter_overrides=[
                Parameter('filter.gate_probability', value=value)])
            try:
                if ok:
                    assert declare_scenario(node).filter.gate_probability == value
                    desc = node.describe_parameter('filter.gate_probability')
                    assert desc.description.endswith('; range [0.5, 1.0)')
                    assert desc.floating_point_range[0].to_value == math.nextafter(1.0, 0.0)
                else:
                    with pytest.raises(ParameterError) as info:
                        declare_scenario(node)
                    assert str(info.value) == ('parameter: filter.gate_probability: value 1.0 '
                                               'is out of range [0.5, 1.0)')
            finally:
                node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
