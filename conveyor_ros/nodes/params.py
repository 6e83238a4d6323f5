"""Declare ROS parameters from dataclass field metadata, with descriptors, ranges and one-line
errors naming the parameter and its allowed range.

Metadata keys (as in ``plant.parameters``): ``description``, ``unit``, ``min``, ``max``,
``min_inclusive``, ``integer`` for numbers; ``choices`` for strings. Fields without numeric
bounds or choices (bools, strings, lists) are declared as they are.
"""
from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Iterable, Mapping

import yaml
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter

from ..plant.parameters import ParameterError, check_value, describe_range

_ROS_MAX = 1e300  # ROS ranges are finite and inclusive; the exact bound is checked by check_value


def spec_of(field: dataclasses.Field) -> dict:
    return dict(field.metadata)


def validate(name: str, value: Any, meta: Mapping[str, Any]) -> Any:
    """Check one value against its metadata; return it normalized or raise ParameterError."""
    if 'choices' in meta:
        if value not in meta['choices']:
            raise ParameterError(name, value, 'one of ' + ', '.join(map(str, meta['choices'])))
        return value
    if 'min' in meta:
        return check_value(name, value, meta)
    if isinstance(meta.get('type_of'), type) and not isinstance(value, meta['type_of']):
        raise ParameterError(name, value, f'a {meta["type_of"].__name__}')
    if meta.get('finite_list'):
        value = list(value)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value):
            raise ParameterError(name, value, 'a list of finite numbers')
        return [float(v) for v in value]
    return value


def _descriptor(name: str, meta: Mapping[str, Any], read_only: bool) -> ParameterDescriptor:
    text = meta.get('description', '')
    if 'min' in meta:
        constraints = describe_range(meta)
    elif 'choices' in meta:
        constraints = 'one of ' + ', '.join(map(str, meta['choices']))
    else:
        constraints = meta.get('unit', '')
    descriptor = ParameterDescriptor(name=name, description=text,
                                     additional_constraints=constraints, read_only=read_only)
    if 'min' in meta:
        # numbers accept int or float from YAML (``rate_hz: 1000``); ranges still documented
        descriptor.dynamic_typing = True
        low = meta['min'] if math.isfinite(meta['min']) else -_ROS_MAX
        high = meta['max'] if math.isfinite(meta['max']) else _ROS_MAX
        if meta.get('integer'):
            descriptor.integer_range = [IntegerRange(
                from_value=int(max(low, -2**62)), to_value=int(min(high, 2**62)), step=0)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(low), to_value=float(high), step=0.0)]
    elif isinstance(meta.get('default'), list):
        descriptor.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    return descriptor


def declare(node, specs: Mapping[str, tuple[Any, Mapping[str, Any]]],
            read_only: Iterable[str] = ()) -> dict:
    """Declare each ``name: (default, metadata)``; return the validated values.

    Raises ParameterError (one line: name, value, allowed range) on the first bad value.
    """
    read_only = set(read_only)
    values = {}
    for name, (default, meta) in specs.items():
        meta = dict(meta, default=default)
        # an empty list has no type of its own: declare the type, read [] for "not set"
        initial = Parameter.Type.DOUBLE_ARRAY if default == [] else default
        try:
            value = node.declare_parameter(name, initial,
                                           _descriptor(name, meta, name in read_only)).value
            if value is None and default == []:
                value = []
        except (InvalidParameterValueException, InvalidParameterTypeException) as error:
            found = re.search(r"value \((.*?)\) for|to '(.*?)' of type", str(error))
            shown = next((g for g in (found.groups() if found else ()) if g), '?')
            allowed = (describe_range(meta) if 'min' in meta else
                       'one of ' + ', '.join(map(str, meta['choices'])) if 'choices' in meta
                       else f'a value like {default!r}')
            raise ParameterError(name, shown, allowed) from None
        values[name] = validate(name, value, meta)
    return values


def specs_from_dataclass(cls, prefix: str = '', skip: Iterable[str] = ()) -> dict:
    skip = set(skip)
    result = {}
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        if isinstance(default, tuple):
            default = list(default)
        result[prefix + field.name] = (default, field.metadata)
    return result


def runtime_guard(specs: Mapping[str, tuple[Any, Mapping[str, Any]]], apply) -> Any:
    """An on-set-parameters callback: validate every changed value against ``specs``; refuse the
    whole change with the reason if any is bad, else ``apply({name: value})``."""

    def callback(parameters) -> SetParametersResult:
        accepted = {}
        for parameter in parameters:
            if parameter.name not in specs:
                continue
            default, meta = specs[parameter.name]
            try:
                accepted[parameter.name] = validate(parameter.name, parameter.value,
                                                    dict(meta, default=default))
            except ParameterError as error:
                return SetParametersResult(successful=False, reason=str(error))
        try:
            apply(accepted)
        except ValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    return callback


# ------------------------------------------------------------------ command-line -p values
# rcl parses each ``-p name:=value`` into the same variant as the params files before it, but
# sets only the field of the new value's type: ``drive.node_id: 1`` from a file and
# ``-p drive.node_id:=1.5`` leave both an integer and a double there, and rclpy reads the first
# one set (bool, integer, double, string, ...), so the command line lost silently whenever its
# type came later in that list. A params file replaces the variant whole, so files are fine. The
# command line's values are therefore parsed here, with rcl's rules, and given to the node as
# its ``parameter_overrides``, which take precedence: the value of the last -p counts, with its
# own type, and is checked like any other (1.5 is refused for an integer).

_TRUE = {'Y', 'y', 'yes', 'Yes', 'YES', 'true', 'True', 'TRUE', 'on', 'On', 'ON'}
_FALSE = {'N', 'n', 'no', 'No', 'NO', 'false', 'False', 'FALSE', 'off', 'Off', 'OFF'}
_INT = re.compile(r'\s*([+-]?)(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)')  # strtol, base 0
_FLOAT = re.compile(r'\s*[+-]?(([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?|inf|infinity|nan)',
                    re.IGNORECASE)  # strtod
_YAML_FLOAT = {'.nan': math.nan, '.NaN': math.nan, '.NAN': math.nan}
_YAML_FLOAT.update({sign + inf: (-math.inf if sign == '-' else math.inf)
                    for sign in ('', '+', '-') for inf in ('.inf', '.Inf', '.INF')})
_VALUE_FLAGS = {'--params-file', '-r', '--remap', '--log-level', '--log-config-file', '-e',
                '--enclave'}


def _scalar(text: str, quoted: bool):
    """A scalar as rcl_yaml_param_parser's get_value types it."""
    if quoted:
        return text
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    match = _INT.fullmatch(text)
    if match:
        sign, digits = match.groups()
        base = 16 if digits[:2] in ('0x', '0X') else 8 if len(digits) > 1 else 10
        value = int(digits, base) * (-1 if sign == '-' else 1)
        if -2**63 <= value < 2**63:
            return value
    if text in _YAML_FLOAT:
        return _YAML_FLOAT[text]
    if _FLOAT.fullmatch(text):
        return float(text)
    return text


def _rule_value(text: str):
    """The value of one -p rule, or None where rcl's own parsing should decide (or refuse)."""
    try:
        node = yaml.compose(text)
    except yaml.YAMLError:
        return None
    if isinstance(node, yaml.ScalarNode):
        return _scalar(node.value, node.style in ("'", '"'))
    if isinstance(node, yaml.SequenceNode) and node.value \
            and all(isinstance(item, yaml.ScalarNode) for item in node.value):
        items = [_scalar(item.value, item.style in ("'", '"')) for item in node.value]
        kinds = {type(item) for item in items}
        return items if len(kinds) == 1 else None
    return None


def _file_names(path: str) -> set[str]:
    """Every parameter name a params file sets, under any node."""
    try:
        with open(path) as stream:
            document = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError):
        return set()
    names = set()

    def walk(prefix, mapping):
        for key, value in mapping.items():
            if isinstance(value, dict):
                walk(f'{prefix}{key}.', value)
            else:
                names.add(f'{prefix}{key}')
    for section in (document or {}).values() if isinstance(document, dict) else ():
        if isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict):
            walk('', section['ros__parameters'])
    return names


def command_line_overrides(argv: list[str], node_name: str | None = None) -> list[Parameter]:
    """The ``-p``/``--param`` values of ``argv``'s ``--ros-args`` sections as Parameters.

    Rules prefixed with another node's name are left out; so is a rule that a later params file
    sets again (there the file's value counts, as in rcl, and rcl gets it right)."""
    values = {}
    inside = False
    tokens = argv[1:]
    index = 0
    while index < len(tokens):
        token = tokens[index]
        following = tokens[index + 1] if index + 1 < len(tokens) else None
        index += 1
        if token == '--ros-args':
            inside = True
        elif token == '--':
            inside = False
        elif not inside:
            continue
        elif token in ('-p', '--param') and following is not None:
            index += 1
            target, separator, text = following.partition(':=')
            if not separator:
                continue
            prefix, _, name = target.rpartition(':')
            if prefix and prefix.lstrip('/') not in (node_name, '**'):
                continue
            value = _rule_value(text)
            if value is None:
                values.pop(name, None)
            else:
                values[name] = value
        elif token == '--params-file' and following is not None:
            index += 1
            for name in _file_names(following) & set(values):
                del values[name]
        elif token in _VALUE_FLAGS:
            index += 1
    return [Parameter(name, value=value) for name, value in values.items()]
