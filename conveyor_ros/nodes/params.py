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

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.parameter import Parameter
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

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
