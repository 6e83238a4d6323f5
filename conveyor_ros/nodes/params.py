"""ROS parameters from `conveyor_ros.config` settings, and back.

This module only maps: each `config.Spec` becomes a declared parameter with a descriptor (its
description, allowed range, read-only flag); the values read back go through the one validator
(`config.check`) and build the Settings dataclass. At runtime `bind` validates a change in the
on-set callback (a refused change never reaches the running loop) and applies it in the
post-set callback (rclpy's ``add_post_set_parameters_callback``).
"""
from __future__ import annotations

import math
import re
from typing import Any, Callable, Iterable

import yaml
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.parameter import Parameter

from ..config import ParameterError, Spec, specs

__all__ = ['ParameterError', 'bind', 'declare', 'declare_settings', 'specs']

_ROS_MAX = 1e300  # ROS ranges are finite and inclusive; the exact bound is checked by config.check


def _descriptor(spec: Spec) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(name=spec.name, description=spec.description,
                                     additional_constraints=spec.allowed,
                                     read_only=spec.read_only)
    if spec.kind in (int, float):
        # numbers accept int or float from YAML (``rate_hz: 1000``); ranges still documented
        descriptor.dynamic_typing = True
        low = spec.meta.get('min', -math.inf)
        high = spec.meta.get('max', math.inf)
        low = low if math.isfinite(low) else -_ROS_MAX
        high = high if math.isfinite(high) else _ROS_MAX
        if spec.kind is int:
            descriptor.integer_range = [IntegerRange(
                from_value=int(max(low, -2**62)), to_value=int(min(high, 2**62)), step=0)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(low), to_value=float(high), step=0.0)]
    elif spec.kind is tuple:
        descriptor.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    return descriptor


def declare(node, settings: Iterable[Spec]) -> dict[str, Any]:
    """Declare each setting; return ``{name: value}`` checked by `config.check`.

    Raises ParameterError (one line: name, value as given, allowed range) on the first bad
    value. Each parameter is declared with a permissive descriptor first, so that whatever a
    params file or the command line gives reaches `config.check` as it is (rclpy's own range
    and type checks would refuse it with their own message), then gets its real descriptor
    (range, type, read-only).
    """
    values = {}
    for spec in settings:
        default = list(spec.default) if spec.kind is tuple else spec.default
        if spec.kind is tuple and not default:
            # an empty list has no type of its own: declare the type with the real descriptor
            # (rclpy then checks the type itself), read None as "not set"
            try:
                value = node.declare_parameter(spec.name, Parameter.Type.DOUBLE_ARRAY,
                                               _descriptor(spec)).value
            except InvalidParameterTypeException:
                raise ParameterError(spec.name, 'a value of another type', spec.allowed) \
                    from None
            values[spec.name] = spec.check(() if value is None else value)
            continue
        value = spec.check(node.declare_parameter(
            spec.name, default, ParameterDescriptor(dynamic_typing=True)).value)
        descriptor = _descriptor(spec)
        if not descriptor.dynamic_typing:
            descriptor.type = Parameter(spec.name, value=_ros_value(spec, value)).type_.value
        node.set_descriptor(spec.name, descriptor)
        values[spec.name] = value
    return values


def show_value(node, name: str, value: Any) -> None:
    """Parameter ``name`` reads ``value`` from now on (get_parameters, ros2 param get, a
    record's metadata) where the node uses a value other than the declared one. A read-only
    parameter cannot be set through set_parameters, even by its node: the value is replaced
    in rclpy's table instead."""
    node._parameters[name] = Parameter(name, value=value)


def _ros_value(spec: Spec, value: Any) -> Any:
    return list(value) if spec.kind is tuple else value


def declare_settings(node, cls, prefix: str = ''):
    """Declare every setting of a Settings dataclass as ``prefix + field``; return the instance
    (cross-field rules included: ParameterError names the parameter)."""
    values = declare(node, specs(cls, prefix))
    return cls.from_mapping({name[len(prefix):]: value for name, value in values.items()},
                            prefix=prefix)


def bind(node, settings: Iterable[Spec], apply: Callable[[dict], None],
         check: Callable[[dict], None] | None = None) -> None:
    """Runtime changes of ``settings``: each new value is checked, then ``check(changes)`` (the
    cross-field rules; it raises ParameterError or ValueError to refuse) in the on-set
    callback, which refuses the whole change with the reason; ``apply(changes)`` runs in the
    post-set callback, with the values as checked, only for a change that was accepted."""
    by_name = {spec.name: spec for spec in settings}

    def checked(parameters) -> dict:
        return {p.name: by_name[p.name].check(() if p.value is None and by_name[p.name].kind
                                              is tuple else p.value)
                for p in parameters if p.name in by_name}

    def on_set(parameters) -> SetParametersResult:
        try:
            changes = checked(parameters)
            if changes and check is not None:
                check(changes)
        except ValueError as error:  # ParameterError included
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def post_set(parameters) -> None:
        changes = checked(parameters)
        if changes:
            apply(changes)

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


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
        # strtol with base 0: 0x.. hexadecimal, 0.. octal, any other digits decimal
        base = 16 if digits[:2] in ('0x', '0X') else 8 if digits[0] == '0' and len(digits) > 1 \
            else 10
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


def unknown_parameters(node) -> list[str]:
    """One line per parameter that a params file or ``-p`` gave this node but that it does not
    declare (a misspelt name is otherwise ignored in silence), with the nearest known name.
    Call it once the node has declared everything it reads."""
    import difflib
    declared = set(node._parameters)
    given = getattr(node, '_parameter_overrides', {}) or {}
    lines = []
    for name in sorted(given):
        if name in declared or name.startswith('qos_overrides.'):
            continue  # QoS overrides are declared with their publisher, later
        near = difflib.get_close_matches(name, sorted(declared), n=1, cutoff=0.6)
        lines.append(f'parameter {name!r} is not a parameter of {node.get_name()} (ignored)'
                     + (f'; did you mean {near[0]!r}?' if near else ''))
    return lines
