"""Table 1 of the paper as a typed, validated structure.

Every physical value is SI and its unit is in the field's metadata (and so in the ROS
parameter descriptor). "All other Table 1 values hold for every section and spring"
(MODEL_NOTES): the N + 2 springs share ``spring_k`` / ``spring_b`` and every body's Coulomb
level is ``coulomb_per_kg * mass``.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import yaml

from ..config import INF, ParameterError, Settings, setting

__all__ = ['INF', 'ParameterError', 'PlantParameters', 'load_ros_parameters']


def _field(default, unit: str, description: str, low: float, high: float = INF,
           low_inclusive: bool = False):
    """Table 1 values are positive unless said otherwise: the low bound is exclusive."""
    return setting(default, description, unit=unit, min=low, max=high,
                   min_inclusive=low_inclusive, read_only=True)


@dataclasses.dataclass(frozen=True)
class PlantParameters(Settings):
    """Physical parameters of the conveyor (Table 1), SI units."""

    sections: int = _field(1, '', 'number N of belt sections', 1, 500, True)
    load_mass: float = _field(0.5, 'kg', 'load mass M', 0.0)
    section_mass: float = _field(0.01, 'kg', 'mass m_i of each belt section', 0.0)
    spring_k: float = _field(20.0, 'N/m', 'linear stiffness k of every belt spring', 0.0)
    spring_b: float = _field(20.0, 'N/m^3', 'cubic stiffness b of every belt spring '
                             '(F = k d + b d^3; b < 0 is a softening spring)', -1e9, 1e9, True)
    hub_inertia: float = _field(0.01, 'kg m^2', 'motor and hub inertia J', 0.0)
    torque_constant: float = _field(2.0, 'N m/A', 'motor torque constant K_m', 0.0)
    back_emf_constant: float = _field(0.1, 'V s/rad', 'back-emf constant K_b', 0.0, INF, True)
    resistance: float = _field(1.0, 'ohm', 'armature resistance R', 0.0)
    inductance: float = _field(0.5, 'H', 'armature inductance L', 0.0)
    motor_radius: float = _field(0.1, 'm', 'drive shaft radius r', 0.0)
    lugre_sigma0: float = _field(10.0, 'N/m', 'LuGre bristle stiffness sigma_0', 0.0)
    lugre_sigma1: float = _field(math.sqrt(10.0), 'N s/m', 'LuGre bristle damping sigma_1',
                                 0.0, INF, True)
    viscous_friction: float = _field(0.5, 'N s/m', 'viscous friction F_v', 0.0, INF, True)
    coulomb_per_kg: float = _field(1.0, 'N/kg', 'Coulomb level per kg of body: F_c = this * mass',
                                   0.0)
    stiction_ratio: float = _field(2.0, '', 'stiction over Coulomb level F_s / F_c', 1.0, INF, True)
    stribeck_velocity: float = _field(0.001, 'm/s', 'Stribeck velocity v_s', 0.0)

    # Per-body and per-spring views, so the models can treat each body and spring alike.
    @property
    def masses(self) -> list[float]:
        """[M, m_1 .. m_N] in kg (index 0 is the load)."""
        return [self.load_mass] + [self.section_mass] * self.sections

    @property
    def coulomb_levels(self) -> list[float]:
        """F_c of each body in N."""
        return [self.coulomb_per_kg * m for m in self.masses]

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any] | None, *, prefix: str = '',
                     strict: bool = False) -> 'PlantParameters':
        """Build from a mapping; keys that are not plant parameters are ignored (a node's
        parameters hold other settings too)."""
        return super().from_mapping(values, prefix=prefix, strict=strict)

    @classmethod
    def from_yaml(cls, path: str) -> 'PlantParameters':
        return cls.from_mapping(load_ros_parameters(path))



def load_ros_parameters(path: str) -> dict:
    """The ``ros__parameters`` of a ROS 2 params file (first node entry, ``/**`` included).

    Accepts a plain mapping too, so a hand-written YAML of just the values works.
    """
    try:
        with open(path, encoding='utf-8') as stream:
            document = yaml.safe_load(stream)
    except OSError as error:
        raise ParameterError('params_file', path, f'a readable YAML file ({error.strerror})') from None
    except yaml.YAMLError as error:
        raise ParameterError('params_file', path, f'valid YAML ({error})') from None
    if not isinstance(document, dict):
        raise ParameterError('params_file', path, 'a YAML mapping')
    merged: dict = {}
    for entry in document.values():
        if isinstance(entry, dict) and 'ros__parameters' in entry:
            merged.update(entry['ros__parameters'] or {})
    return merged or document
