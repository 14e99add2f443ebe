"""
Typed configuration: frozen dataclasses hold every default once; YAML is validated against them.

A dataclass field may carry ``metadata`` built with :func:`spec`:

- ``unit``: the SI unit (documentation, ROS parameter descriptions);
- ``doc``: one line of description;
- ``range``: ``(lo, hi)`` inclusive bounds for numbers and for every element of a tuple;
  ``lo_open`` / ``hi_open`` make a bound exclusive.  One source for the range as described and as
  enforced: :func:`range_text` writes it (``[0.5, 1.0)``) for error messages and the ROS
  parameter descriptions, :func:`accepted_bounds` gives the closed bounds of exactly the values
  that :func:`from_mapping` accepts (an open float bound moved inward by one ulp), which are
  both its check and the ROS descriptor's ``FloatingPointRange`` / ``IntegerRange``;
- ``choices``: the allowed strings;
- ``length``: the exact length of a tuple field (``inner_length`` for a tuple of tuples);
- ``read_only``: the value must not change at run time (ROS parameters).

Supported field types: ``float``, ``int``, ``bool``, ``str``, ``tuple[float, ...]``,
``tuple[tuple[float, ...], ...]`` and nested config dataclasses.

Every error is a :class:`ConfigError` whose message starts with ``<file>: <dotted.key>:``.

Every YAML text of the package is read by :func:`parse_yaml`, PyYAML's safe loader (so tags such
as ``!!python/object/apply`` are refused) with the scalars typed as ROS 2 reads them, because
each scenario file is also a ROS 2 parameters file (``rcl_yaml_param_parser``, Jazzy).  PyYAML
alone follows YAML 1.1, where ``1e-6`` is a string; YAML 1.2 and ROS read it as a float:

- **floats**: YAML 1.2 core forms with a point or an exponent: ``1e-6``, ``1E6``, ``.5``, ``1.``,
  ``-2.5e+3``, and ``.inf``, ``-.Inf``, ``.nan`` (refused later as non-finite);
- **ints**: ``-3``, ``+7``, ``0``, ``0x1A``;
- **bools**: rcl's words, a superset of YAML 1.2's ``true``/``false``: ``y Y yes Yes YES true True
  TRUE on On ON`` and ``n N no No NO false False FALSE off Off OFF`` (so a file means the same to
  the CLI and to the nodes);
- **null**: ``~``, ``null``, ``Null``, ``NULL`` and the empty value (refused by every typed field);
- everything else, and every quoted scalar (``'1e-6'``, ``"yes"``), is a **string**.  That
  includes the forms on which YAML 1.2 and rcl disagree, so that a number field refuses them,
  naming the key, instead of silently taking one reading: ``017`` (rcl: octal 15, YAML 1.2: 17),
  ``0o17``, ``inf``, ``nan``, ``0x1p3``, and YAML 1.1's ``1_000``, ``1:30`` and dates.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import re
import typing
from pathlib import Path
from typing import Any, Mapping, Protocol

__all__ = ['ConfigError', 'spec', 'from_mapping', 'to_mapping', 'parse_yaml', 'dump_yaml', 'load_yaml_mapping',
           'load_dataclass', 'replace_path', 'apply_overrides', 'field_specs', 'range_text',
           'accepted_bounds']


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


def range_text(meta: Mapping) -> str:
    """The range of a field's ``meta`` as written in messages and descriptions, e.g. ``[0.5, 1.0)``."""
    bounds = meta.get('range')
    if bounds is None:
        return ''
    lo, hi = bounds
    return (f"{'(' if meta.get('lo_open') else '['}{lo}, {hi}"
            f"{')' if meta.get('hi_open') else ']'}")


def accepted_bounds(meta: Mapping, kind: type) -> tuple[float | int | None, float | int | None]:
    """
    The closed bounds ``(lo, hi)`` of exactly the ``kind`` values the field accepts (``None``: no
    bound): an open float bound moves one ulp inward (``math.nextafter``), an open int bound by 1.
    """
    bounds = meta.get('range')
    if bounds is None:
        return None, None
    lo, hi = bounds
    if lo is not None and meta.get('lo_open'):
        lo = math.nextafter(float(lo), math.inf) if kind is float else int(lo) + 1
    if hi is not None and meta.get('hi_open'):
        hi = math.nextafter(float(hi), -math.inf) if kind is float else int(hi) - 1
    return lo, hi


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
    lo, hi = accepted_bounds(meta, kind)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f'{_where(source, key)}: value {value!r} is out of range '
                          f'{range_text(meta)}')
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


# ---------------------------------------------------------------- YAML scalars as ROS reads them
_ROS_TRUE = frozenset(('y', 'Y', 'yes', 'Yes', 'YES', 'true', 'True', 'TRUE', 'on', 'On', 'ON'))
_ROS_FALSE = frozenset(('n', 'N', 'no', 'No', 'NO', 'false', 'False', 'FALSE', 'off', 'Off', 'OFF'))
_INT_RE = re.compile(r'(?:[-+]?(?:0|[1-9][0-9]*)|0x[0-9a-fA-F]+)\Z')
_FLOAT_RE = re.compile(r'(?:[-+]?(?:\.[0-9]+|[0-9]+\.[0-9]*)(?:[eE][-+]?[0-9]+)?'
                       r'|[-+]?[0-9]+[eE][-+]?[0-9]+|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))\Z')
_BOOL_RE = re.compile('(?:' + '|'.join(sorted(_ROS_TRUE | _ROS_FALSE)) + r')\Z')
# PyYAML's (YAML 1.1) implicit types that the loader replaces or drops
_RETYPED = frozenset(f'tag:yaml.org,2002:{t}' for t in ('bool', 'int', 'float', 'timestamp', 'value'))


@functools.lru_cache(maxsize=1)
def _ros_yaml_loader() -> type:
    """The safe loader with the implicit scalar types of the module docstring (built on first use)."""
    import yaml

    def bad(node: 'yaml.Node', kind: str) -> 'yaml.MarkedYAMLError':
        return yaml.MarkedYAMLError(problem=f'{node.value!r} is not {kind} (as YAML 1.2 and ROS 2 '
                                    f'read it)', problem_mark=node.start_mark)

    def construct_bool(loader: 'yaml.SafeLoader', node: 'yaml.ScalarNode') -> bool:
        value = loader.construct_scalar(node)
        if value in _ROS_TRUE or value in _ROS_FALSE:
            return value in _ROS_TRUE
        raise bad(node, 'a bool')

    def construct_int(loader: 'yaml.SafeLoader', node: 'yaml.ScalarNode') -> int:
        value = loader.construct_scalar(node)
        if not _INT_RE.match(value):
            raise bad(node, 'an int')
        return int(value, 0)

    def construct_float(loader: 'yaml.SafeLoader', node: 'yaml.ScalarNode') -> float:
        value = loader.construct_scalar(node)
        if not (_FLOAT_RE.match(value) or _INT_RE.match(value)):         # !!float 3 is 3.0
            raise bad(node, 'a float')
        if value.lstrip('+-').lower() in ('.inf', '.nan'):
            return float(value.replace('.', '', 1))                    # float('-inf'), float('nan')
        return float(int(value, 0)) if _INT_RE.match(value) else float(value)

    class RosYamlLoader(yaml.SafeLoader):
        yaml_implicit_resolvers = {
            first: [(tag, rx) for tag, rx in resolvers if tag not in _RETYPED]
            for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}

    RosYamlLoader.add_implicit_resolver('tag:yaml.org,2002:bool', _BOOL_RE, list('yYnNtTfFoO'))
    RosYamlLoader.add_implicit_resolver('tag:yaml.org,2002:int', _INT_RE, list('-+0123456789'))
    RosYamlLoader.add_implicit_resolver('tag:yaml.org,2002:float', _FLOAT_RE, list('-+0123456789.'))
    RosYamlLoader.add_constructor('tag:yaml.org,2002:bool', construct_bool)
    RosYamlLoader.add_constructor('tag:yaml.org,2002:int', construct_int)
    RosYamlLoader.add_constructor('tag:yaml.org,2002:float', construct_float)
    return RosYamlLoader


def parse_yaml(text: str) -> Any:
    """
    The one YAML reader of the package: one document, safe loading, scalars typed as ROS 2 reads
    them (module docstring: ``1e-6`` is a float, ``'1e-6'`` a string).

    :raises yaml.YAMLError: malformed YAML, a refused tag, or an explicit tag on a scalar that is
        not of its type (``!!int 017``).
    """
    import yaml

    return yaml.load(text, Loader=_ros_yaml_loader())  # noqa: S506 (a SafeLoader subclass)


@functools.lru_cache(maxsize=1)
def _ros_yaml_dumper() -> type:
    """
    The safe dumper that quotes every string that would not read back as a string: by
    :func:`parse_yaml` (``'1e-6'``, ``'y'``, ``'on'``) or by a YAML 1.1 reader (``'017'``,
    ``'2026-01-01'``, ``'1_000'``), so the text means the same to every reader.
    """
    import yaml

    class RosYamlDumper(yaml.SafeDumper):
        yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeDumper.yaml_implicit_resolvers.items()}

    for first, resolvers in _ros_yaml_loader().yaml_implicit_resolvers.items():
        known = RosYamlDumper.yaml_implicit_resolvers.setdefault(first, [])
        known.extend(r for r in resolvers if r not in known)
    return RosYamlDumper


def dump_yaml(data: Any, **kwargs: Any) -> str:
    """
    The one YAML writer of the package's configuration texts (``yaml.dump`` keyword arguments):
    ``parse_yaml(dump_yaml(x)) == x`` for every mapping of strings, numbers, bools and lists.
    """
    import yaml

    kwargs.setdefault('sort_keys', False)
    return yaml.dump(data, Dumper=_ros_yaml_dumper(), **kwargs)


def load_yaml_mapping(path: str | Path) -> dict:
    """
    Read a YAML file with :func:`parse_yaml`; every failure is a :class:`ConfigError` naming it
    (unreadable, not UTF-8, malformed, no settings at all, not a mapping at the top).
    """
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as err:
        raise ConfigError(f'{path}: cannot read config file: {err.strerror}') from None
    except UnicodeDecodeError as err:
        raise ConfigError(f'{path}: not a text (UTF-8) file: byte {err.object[err.start]:#04x} at '
                          f'offset {err.start}') from None
    try:
        data = parse_yaml(text)
    except yaml.constructor.ConstructorError as err:
        raise ConfigError(f'{path}: refused YAML construct (safe loading only): '
                          f'{err.problem}') from None
    except yaml.YAMLError as err:
        mark = getattr(err, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
        raise ConfigError(f'{path}: malformed YAML{where}: '
                          f'{getattr(err, "problem", None) or err}') from None
    if data is None:                 # (an empty file, or comments only: a failed copy, not "the defaults")
        raise ConfigError(f'{path}: no settings (the file is empty or holds only comments; '
                          'write {} for every default)')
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
    Apply ``KEY=VALUE`` overrides (``'filter.kind=ekf'``, ``'mast.thermal_var=[1e-6, ...]'``; the
    value is read by :func:`parse_yaml`, as in a file) with :func:`replace_path`, so they are
    validated by the same rules as a file.
    """
    import yaml

    for item in items or ():
        key, sep, text = item.partition('=')
        if not sep:
            raise ConfigError(f'{source} {item!r}: expected KEY=VALUE')
        try:
            value = parse_yaml(text)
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
