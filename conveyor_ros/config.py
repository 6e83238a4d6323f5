"""One way to declare, check and apply a setting, for every layer (no ROS, no CAN here).

Every group of settings (plant, sensors, simulation, interface, PID, bus, each drive protocol,
recording, controller) is a frozen dataclass of `Settings` whose fields are made with
`setting`: default, description, unit, allowed range or choices, read-only. The field's
annotation is its type (``float``, ``int``, ``bool``, ``str`` or ``tuple[float, ...]``).

One validator, `check`, and one message format for every refused value::

    parameter 'rate_hz' = 0.0 is invalid: allowed (0, 10000] Hz

`nodes.params` maps these dataclasses to ROS parameter descriptors and back; the YAML files in
``config/`` and the parameter tables in ``docs/`` are checked against them by a test.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Mapping

from conveyor_ros.errors import ConveyorError

INF = math.inf

#: the value types a setting can have (its dataclass annotation, as a string or a type)
KINDS = {'float': float, 'int': int, 'bool': bool, 'str': str, 'tuple[float, ...]': tuple,
         'tuple': tuple,
         float: float, int: int, bool: bool, str: str, tuple: tuple}


class ParameterError(ConveyorError, ValueError):
    """A setting has a value outside what is allowed; the message names it and the range."""

    def __init__(self, name: str, value: Any, allowed: str):
        super().__init__(f'parameter {name!r} = {value!r} is invalid: allowed {allowed}')
        self.name = name
        self.value = value
        self.allowed = allowed

    def renamed(self, name: str) -> 'ParameterError':
        """The same error under the setting's full (prefixed) name."""
        return ParameterError(name, self.value, self.allowed)


def setting(default, description: str, *, unit: str = '', min: float | None = None,
            max: float | None = None, min_inclusive: bool = True, max_inclusive: bool = True,
            choices: typing.Sequence | None = None, read_only: bool = False):
    """A dataclass field that is a setting. ``min``/``max`` bound numbers (inclusive unless
    said otherwise); ``choices`` lists a string's allowed values; ``read_only`` settings are
    fixed once the node runs (structural: the loop or the plant is built from them)."""
    metadata = {'description': description, 'unit': unit, 'read_only': read_only,
                'min_inclusive': min_inclusive, 'max_inclusive': max_inclusive}
    if min is not None:
        metadata['min'] = min
    if max is not None:
        metadata['max'] = max
    if choices is not None:
        metadata['choices'] = tuple(choices)
    if isinstance(default, list):
        default = tuple(default)
    return dataclasses.field(default=default, metadata=metadata)


@dataclasses.dataclass(frozen=True)
class Spec:
    """One setting as the ROS side and the documentation see it."""

    name: str
    kind: type  # float, int, bool, str or tuple (of floats)
    default: Any
    description: str
    unit: str
    read_only: bool
    meta: Mapping[str, Any]

    @property
    def allowed(self) -> str:
        return allowed(self.kind, self.meta)

    def check(self, value: Any, name: str | None = None) -> Any:
        return check(name or self.name, value, self.kind, self.meta)


def kind_of(field: dataclasses.Field) -> type:
    kind = KINDS.get(field.type)
    if kind is None:
        raise TypeError(f'setting {field.name}: unsupported type {field.type!r}')
    return kind


def _number(value: float, kind: type = float) -> str:
    if value in (INF, -INF):
        return 'inf' if value > 0 else '-inf'
    return str(int(value)) if kind is int else f'{value:g}'


def allowed(kind: type, meta: Mapping[str, Any]) -> str:
    """What a setting accepts, e.g. ``(0, inf) kg``, ``integer in [1, 127]``, ``one of a, b``."""
    unit = f" {meta['unit']}" if meta.get('unit') else ''
    if kind is bool:
        return 'true or false'
    if kind is str:
        if meta.get('choices'):
            return 'one of ' + ', '.join(map(str, meta['choices']))
        return 'a string'
    if kind is tuple:
        return f'a list of finite numbers{unit}'
    low, high = meta.get('min', -INF), meta.get('max', INF)
    left = '[' if meta.get('min_inclusive', True) and low != -INF else '('
    right = ']' if meta.get('max_inclusive', True) and high != INF else ')'
    prefix = 'integer in ' if kind is int else ''
    return f'{prefix}{left}{_number(low, kind)}, {_number(high, kind)}{right}{unit}'


def check(name: str, value: Any, kind: type, meta: Mapping[str, Any]) -> Any:
    """The one validator: ``value`` converted to the setting's type, or ParameterError."""
    text = allowed(kind, meta)
    if kind is bool:
        if not isinstance(value, bool):
            raise ParameterError(name, value, text)
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ParameterError(name, value, text)
        if meta.get('choices') and value not in meta['choices']:
            raise ParameterError(name, value, text)
        return value
    if kind is tuple:
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ParameterError(name, value, text)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                   for v in value):
            raise ParameterError(name, value, text)
        return tuple(float(v) for v in value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(name, value, text)
    if kind is int:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int):
            raise ParameterError(name, value, text)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(name, value, text)
    low, high = meta.get('min', -INF), meta.get('max', INF)
    too_low = value < low if meta.get('min_inclusive', True) else value <= low
    too_high = value > high if meta.get('max_inclusive', True) else value >= high
    if too_low or too_high:
        raise ParameterError(name, value, text)
    return value


def specs(cls_or_obj, prefix: str = '') -> list[Spec]:
    """Every setting of a Settings dataclass, with its full name (``prefix + field``)."""
    out = []
    for field in dataclasses.fields(cls_or_obj):
        if 'description' not in field.metadata:
            continue  # not a setting (derived or internal state)
        default = field.default
        if default is dataclasses.MISSING:
            default = field.default_factory()
        out.append(Spec(prefix + field.name, kind_of(field), default,
                        field.metadata['description'], field.metadata.get('unit', ''),
                        field.metadata.get('read_only', False), field.metadata))
    return out


@dataclasses.dataclass(frozen=True)
class Settings:
    """Base of every group of settings: each field checked on construction (so an instance
    is always valid), cross-field rules in `check_fields`."""

    def __post_init__(self):
        for field in dataclasses.fields(self):
            if 'description' in field.metadata:
                value = check(field.name, getattr(self, field.name), kind_of(field),
                              field.metadata)
                object.__setattr__(self, field.name, value)
        self.check_fields()

    def check_fields(self) -> None:
        """Rules between fields; raise ParameterError naming the field that must change."""

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any] | None, *, prefix: str = '',
                     strict: bool = True):
        """Build from ``{field: value}``; errors carry ``prefix + field``. Unknown keys are an
        error when ``strict`` (a typo must not pass for a default), else ignored."""
        values = dict(values or {})
        names = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown and strict:
            known = ', '.join(prefix + n for n in sorted(names))
            raise ParameterError(prefix + unknown[0], values[unknown[0]],
                                 f'a known setting: {known}')
        try:
            return cls(**{k: v for k, v in values.items() if k in names})
        except ParameterError as error:
            raise error.renamed(prefix + error.name) from None

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {field.name: (list(v) if isinstance(v := getattr(self, field.name), tuple) else v)
                for field in dataclasses.fields(self)}


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, tuple):
        return '[' + ', '.join(map(repr, value)) + ']'
    if isinstance(value, str):
        return value if value else '""'
    return repr(value)


def markdown_row(spec: Spec) -> str:
    """The setting as a row of the parameter tables in docs/interface.md (a test holds the
    docs to these rows): name, default, unit, allowed, description."""
    bounds = allowed(spec.kind, {**spec.meta, 'unit': ''})
    return (f'| `{spec.name}` | `{_yaml_value(spec.default)}` | {spec.unit} | {bounds} | '
            f'{spec.description} |')
