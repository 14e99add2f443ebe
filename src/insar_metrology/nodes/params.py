"""
ROS 2 parameters declared from the scenario dataclasses (one source for every default).

Every node declares the whole :class:`ScenarioConfig` as parameters (``geometry.m_ics_m``,
``camera.rate_hz``, ...), with a description that carries the unit, the dataclass range as a ROS
range where ROS can express it, and ``read_only`` except for the few filter settings that may be
tuned at run time.  So one parameters file (``config/<x>.yaml``, ``/**`` block) serves all nodes,
and a key that no node knows (a typo) is an error, not silently ignored.

The values are then validated by the same code as a YAML file
(:func:`insar_metrology.core.configtools.from_mapping`), so a bad value stops the node with a
message naming the parameter.
"""

from __future__ import annotations

import math
import typing

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.configtools import (ConfigError, accepted_bounds, field_specs, from_mapping,
                                              range_text, replace_path)

__all__ = ['RUNTIME_TUNABLE', 'declare_scenario', 'ParameterError']

# Parameters that may change at run time (validated by the same rules); all others are read-only.
RUNTIME_TUNABLE = frozenset({'filter.gate_probability', 'filter.gate_enabled', 'filter.lockout_count',
                             'filter.lockout_action', 'filter.lockout_widen'})
_SOURCE = 'parameter'


class ParameterError(ConfigError):
    """A ROS parameter is invalid; the message names it."""


def _descriptor(name: str, tp, meta) -> ParameterDescriptor:
    """
    The ROS descriptor of one scenario key: its description ends with the range as enforced
    (:func:`~insar_metrology.core.configtools.range_text`), and its ``FloatingPointRange`` /
    ``IntegerRange`` are the closed bounds of exactly the accepted values
    (:func:`~insar_metrology.core.configtools.accepted_bounds`; a tuple's range is in the text only).
    """
    unit = meta.get('unit') or ''
    doc = meta.get('doc') or ''
    description = f'{doc} [{unit}]' if unit else doc
    if range_text(meta):
        description += f'; range {range_text(meta)}'
    desc = ParameterDescriptor(
        name=name,
        description=description,
        read_only=name not in RUNTIME_TUNABLE,
        # our own check (same rules as files) answers a wrong type, naming the key
        dynamic_typing=name in RUNTIME_TUNABLE,
    )
    if tp in (float, int):
        lo, hi = accepted_bounds(meta, tp)
        if tp is float and lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                            step=0.0)]
        elif tp is int and lo is not None and hi is not None and hi < 2**63:
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    choices = meta.get('choices')
    if choices:
        desc.additional_constraints = f'one of {list(choices)}'
    return desc


def _ros_default(tp, value):
    if typing.get_origin(tp) is tuple:
        return [float(v) for v in value]
    return value


def _nest(flat: dict) -> dict:
    out: dict = {}
    for dotted, value in flat.items():
        d = out
        parts = dotted.split('.')
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = list(value) if isinstance(value, (list, tuple)) else value
    return out


def declare_scenario(node: Node) -> ScenarioConfig:
    """
    Declare every scenario parameter on ``node`` and return the validated configuration.

    :raises ParameterError: naming the parameter, for an unknown parameter in the overrides, a
        wrong type, an out-of-range or non-finite value.
    """
    specs = field_specs(ScenarioConfig)
    names = {name for name, *_ in specs}
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    # a node's own parameters, declared before this call (the visualizer's view.*), are not unknown
    unknown = sorted(k for k in overrides if k not in names and k != 'use_sim_time' and not node.has_parameter(k))
    if unknown:
        raise ParameterError(f'{_SOURCE}: {unknown[0]}: unknown parameter (not a scenario key; '
                             f'see config/paper_a.yaml for the layout)')
    flat = {}
    for name, tp, default, meta in specs:
        try:
            param = node.declare_parameter(name, _ros_default(tp, default), _descriptor(name, tp, meta))
        except InvalidParameterTypeException as err:
            raise ParameterError(f'{_SOURCE}: {name}: wrong type: {err}') from None
        except InvalidParameterValueException as err:
            raise ParameterError(f'{_SOURCE}: {name}: invalid value: {err}') from None
        flat[name] = param.value
    try:
        return from_mapping(ScenarioConfig, _nest(flat), source=_SOURCE)
    except ConfigError as err:
        raise ParameterError(str(err)) from None


def add_runtime_validation(node: Node, get_cfg: typing.Callable[[], ScenarioConfig],
                           apply: typing.Callable[[ScenarioConfig], None]) -> None:
    """
    Validate run-time parameter changes by the same rules as files: ``replace_path`` on the
    current config; ``apply(new_cfg)`` is called only if every change is valid.
    """
    def on_set(params) -> SetParametersResult:
        cfg = get_cfg()
        try:
            for p in params:
                if p.name == 'use_sim_time':
                    continue
                if p.name not in RUNTIME_TUNABLE:
                    raise ConfigError(f'{_SOURCE}: {p.name}: read-only at run time')
                value = list(p.value) if isinstance(p.value, (list, tuple)) else p.value
                cfg = replace_path(cfg, p.name, value, source=_SOURCE)
        except ConfigError as err:
            return SetParametersResult(successful=False, reason=str(err))
        apply(cfg)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
