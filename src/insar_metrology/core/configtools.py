"""
Typed configuration: frozen dataclasses hold every default once; YAML is validated against them.

A dataclass field may carry ``metadata`` built with :func:`spec`:

- ``unit``: the SI unit (documentation, ROS parameter descriptions);
- ``doc``: one line of description;
- ``range``: ``(lo, hi)`` inclusive bounds for numbers and for every element of a tuple;
  ``lo_open`` / ``hi_open`` make a bound exclusive;
- ``choices``: the allowed strings;
- ``length``: the exact length of a tuple field (``inner_length`` for a tuple of tuples);
- ``read_only``: the value must not change at run time (ROS parameters).

Supported field types: ``float``, ``int``, ``bool``, ``str``, ``tuple[float, ...]``,
``tuple[tuple[float, ...], ...]`` and nested config dataclasses.

Every error is a :class:`ConfigError` whose message starts with ``<file>: <dotted.key>:``.
YAML is read with ``yaml.safe_load`` only, so tags such as ``!!python/object/apply`` are refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from pathlib import Path
from typing import Any, Mapping, Protocol

__all__ = ['ConfigError', 'spec', 'from_mapping', 'to_mapping', 'load_yaml_mapping', 'load_dataclass',
           'replace_path', 'apply_overrides', 'field_specs']


class SubParsers(Protocol):
    """What ``ArgumentParser.add_subparsers()`` returns, as the commands' registry functions use it."""

    def add_parser(self, name: str, **kwargs: Any) -> 'argparse.ArgumentParser': ...


class ConfigError(ValueError):
    """A configuration value, key or file is invalid. The message names the file and the key."""


def spec(default: Any, *, unit: str = '', doc: str = '', range: tuple | None = None,  # noqa: A002
         lo_open: bool = False, hi_open: bool = False, choices: tuple | None = None,
         length: int | None = None, inner_length: int | None = None,
         read_only: bool = False) -> Any:
    """A dataclass field with a default and validation metadata (see the module docstring)."""
    meta = dict(unit=unit, doc=doc, range=range, lo_open=lo_open, hi_open=hi_open,
                choices=choices, length=length, inner_length=inner_length,
                read_only=read_only)
    if isinstance(default, (list, dict)):
        raise TypeError('mutable defaults are not allowed; use tuples')
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _where(source: str, key: str) -> str:
    return f'{source}: {key}' if key else source


def _check_number(value: Any, kind: type, key: str, source: str, meta: Mapping) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f'{_where(source, key)}: expected {kind.__name__}, got '
                          f'{type(value).__name__} {value!r}')
    if kind is int and not isinstance(value, int):
        raise ConfigError(f'{_where(source, key)}: expected int, got float {value!r}')
    if kind is float:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f'{_where(source, key)}: value {value!r} is not finite')
    bounds = meta.get('range')
    if bounds is not None:
        lo, hi = bounds
        bad_lo = lo is not None and (value <= lo if meta.get('lo_open') else value < lo)
        bad_hi = hi is not None and (value >= hi if meta.get('hi_open') else value > hi)
        if bad_lo or bad_hi:
            left = '(' if meta.get('lo_open') else '['
            right = ')' if meta.get('hi_open') else ']'
            raise ConfigError(f'{_where(source, key)}: value {value!r} is out of range '
                              f'{left}{lo}, {hi}{right}')
    return value


def _convert(value: Any, tp: Any, key: str, source: str, meta: Mapping) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f'{_where(source, key)}: expected a mapping, got {type(value).__name__}')
        return from_mapping(tp, value, source=source, prefix=key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f'{_where(source, key)}: expected bool, got {type(value).__name__} '
                              f'{value!r}')
        return value
    if tp in (int, float):
        return _check_number(value, tp, key, source, meta)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f'{_where(source, key)}: expected str, got {type(value).__name__} '
                              f'{value!r}')
        choices = meta.get('choices')
        if choices is not None and value not in choices:
            raise ConfigError(f'{_where(source, key)}: {value!r} is not one of {list(choices)}')
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{_where(source, key)}: expected a list, got {type(value).__name__} '
                              f'{value!r}')
        length = meta.get('length')
        if length is not None and len(value) != length:
            raise ConfigError(f'{_where(source, key)}: expected {length} elements, got {len(value)}')
        inner = typing.get_args(tp)[0]
        if typing.get_origin(inner) is tuple:
            inner_meta = {**meta, 'length': meta.get('inner_length')}
        else:
            inner_meta = {**meta, 'length': None}
        out = [_convert(item, inner, f'{key}[{i}]', source, inner_meta) for i, item in enumerate(value)]
        return tuple(out)
    raise TypeError(f'unsupported config field type {tp!r} at {key}')


def from_mapping(cls: type, data: Mapping, *, source: str = '<mapping>', prefix: str = '') -> Any:
    """
    Build the dataclass ``cls`` from a (YAML) mapping, validating every key.

    Missing keys take the dataclass default.  Unknown keys, wrong types, non-finite numbers and
    out-of-range values raise :class:`ConfigError` naming ``source`` and the dotted key.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f'{_where(source, prefix)}: expected a mapping, got {type(data).__name__}')
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in data:
        if name not in fields:
            key = f'{prefix}.{name}' if prefix else str(name)
            raise ConfigError(f'{_where(source, key)}: unknown key (allowed: {", ".join(fields)})')
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            continue
        key = f'{prefix}.{name}' if prefix else name
        kwargs[name] = _convert(data[name], hints[name], key, source, f.metadata)
    try:
        return cls(**kwargs)
    except ConfigError as err:  # cross-field checks in __post_init__
        raise ConfigError(f'{_where(source, prefix)}: {err}') from None


def to_mapping(obj: Any) -> dict:
    """The inverse of :func:`from_mapping`: plain dicts, lists and numbers (YAML/JSON ready)."""
    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v
    return conv(obj)


def load_yaml_mapping(path: str | Path) -> dict:
    """Read a YAML file with the safe loader; every failure is a :class:`ConfigError` naming it."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as err:
        raise ConfigError(f'{path}: cannot read config file: {err.strerror}') from None
    try:
        data = yaml.safe_load(text)
    except yaml.constructor.ConstructorError as err:
        raise ConfigError(f'{path}: refused YAML construct (safe loading only): '
                          f'{err.problem}') from None
    except yaml.YAMLError as err:
        mark = getattr(err, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
        raise ConfigError(f'{path}: malformed YAML{where}: '
                          f'{getattr(err, "problem", None) or err}') from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f'{path}: top level must be a mapping, got {type(data).__name__}')
    return data


def load_dataclass(cls: type, path: str | Path) -> Any:
    """Load and validate a YAML file into the config dataclass ``cls``."""
    return from_mapping(cls, load_yaml_mapping(path), source=str(path))


def replace_path(obj: Any, dotted: str, value: Any, *, source: str = '<override>') -> Any:
    """
    Return a copy of the config ``obj`` with the field at ``dotted`` (``'simulation.seed'``)
    replaced by ``value``, validated by the same rules as a YAML file.
    """
    def rec(node: Any, parts: list[str], done: str) -> Any:
        head = parts[0]
        key = f'{done}.{head}' if done else head
        names = {f.name: f for f in dataclasses.fields(node)}
        if head not in names:
            raise ConfigError(f'{source}: {dotted}: unknown key')
        if len(parts) > 1:
            return dataclasses.replace(node, **{head: rec(getattr(node, head), parts[1:], key)})
        hints = typing.get_type_hints(type(node))
        converted = _convert(value, hints[head], key, source, names[head].metadata)
        return dataclasses.replace(node, **{head: converted})

    try:
        return rec(obj, dotted.split('.'), '')
    except ConfigError:
        raise
    except ValueError as err:
        raise ConfigError(f'{source}: {dotted}: {err}') from None


def apply_overrides(obj: Any, items: typing.Iterable[str] | None, *, source: str = '--set') -> Any:
    """
    Apply ``KEY=VALUE`` overrides (``'filter.kind=ekf'``; the value is read as YAML) with
    :func:`replace_path`, so they are validated by the same rules as a file.
    """
    import yaml

    for item in items or ():
        key, sep, text = item.partition('=')
        if not sep:
            raise ConfigError(f'{source} {item!r}: expected KEY=VALUE')
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError(f'{source} {item!r}: the value is not valid YAML') from None
        obj = replace_path(obj, key.strip(), value, source=source)
    return obj


def field_specs(cls: type, prefix: str = '') -> list[tuple[str, Any, Any, Mapping]]:
    """Flatten ``cls`` into ``(dotted_name, type, default, metadata)`` rows (for ROS parameters)."""
    rows = []
    hints = typing.get_type_hints(cls)
    default_obj = cls()
    for f in dataclasses.fields(cls):
        name = f'{prefix}.{f.name}' if prefix else f.name
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(field_specs(tp, name))
        else:
            rows.append((name, tp, getattr(default_obj, f.name), f.metadata))
    return rows
