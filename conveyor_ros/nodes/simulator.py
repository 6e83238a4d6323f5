"""``ros2 run conveyor_ros simulator``: the conveyor plant in real time behind the shared
conveyor interface (see ``conveyor_interface``)."""
from __future__ import annotations

import sys

from rclpy.node import Node

from ..plant.backend import SensorModel, SimulatedConveyor
from ..plant.models import MODEL_NAMES
from ..plant.parameters import PlantParameters
from ..plant.simulation import DEFAULT_STEP, InitialState
from .conveyor_interface import ConveyorInterface
from .params import declare, specs_from_dataclass
from .run import run

SIMULATION_PARAMETERS = {
    'model': ('nonlinear', {'description': 'which of the paper\'s models runs',
                            'choices': list(MODEL_NAMES)}),
    'integration_step': (DEFAULT_STEP, {'unit': 's', 'description': 'fixed integration step; '
                                        'a whole fraction of 1/rate_hz', 'min': 0.0,
                                        'max': 0.01}),
    'linearization_alpha': (0.0, {'unit': 'm', 'description': 'equilibrium alpha of the '
                                  'linearized model (eq. 15)', 'min': -1e6, 'max': 1e6,
                                  'min_inclusive': True}),
    'linearization_q': (0.5, {'unit': '', 'description': 'generalized Jacobian weight q',
                              'min': 0.0, 'max': 1.0, 'min_inclusive': True}),
}
INITIAL_STATE_PARAMETERS = {
    'initial_' + name: (default, meta) for name, (default, meta) in {
        'load_position': (0.0, {'unit': 'm', 'description': 'x_m at start and after ~/reset'}),
        'motor_angle': (0.0, {'unit': 'rad', 'description': 'theta at start and after ~/reset'}),
        'load_velocity': (0.0, {'unit': 'm/s', 'description': 'v_m at start'}),
        'motor_velocity': (0.0, {'unit': 'rad/s', 'description': 'omega at start'}),
        'armature_current': (0.0, {'unit': 'A', 'description': 'i_a at start'}),
    }.items()
}
for _default, _meta in INITIAL_STATE_PARAMETERS.values():
    _meta.update(min=-1e9, max=1e9, min_inclusive=True)
INITIAL_STATE_PARAMETERS['initial_section_positions'] = (
    [], {'unit': 'm', 'description': 'x_1..x_N at start (empty: all 0)', 'finite_list': True})


class SimulatorNode(Node):
    NODE_NAME = 'conveyor_simulator'

    def __init__(self, **node_options):
        super().__init__(self.NODE_NAME, **node_options)
        self.interface = ConveyorInterface(self, self._make_backend, simulated_clock=True)

    def start(self) -> None:
        """Run the plant (after construction, so that a signal meanwhile finds a whole node)."""
        self.interface.backend.activate()
        self.interface.start()
        s = self.interface.settings
        self.get_logger().info(
            f'{self.backend_summary} at {s["rate_hz"]:g} Hz, voltage_limit {s["voltage_limit"]:g} V, '
            f'command_timeout {s["command_timeout"]:g} s')

    def _make_backend(self, period: float) -> SimulatedConveyor:
        # Structural values cannot change at runtime: the plant is built from them once.
        plant_specs = specs_from_dataclass(PlantParameters)
        sensor_specs = specs_from_dataclass(SensorModel)
        everything = {**SIMULATION_PARAMETERS, **plant_specs, **INITIAL_STATE_PARAMETERS,
                      **sensor_specs}
        values = declare(self, everything, read_only=everything)
        params = PlantParameters.from_mapping(values)
        initial = InitialState(
            **{k[len('initial_'):]: v for k, v in values.items()
               if k.startswith('initial_') and k != 'initial_section_positions'},
            section_positions=tuple(values['initial_section_positions']))
        initial.vector(params.sections, 3 * params.sections + 6)  # validates the lengths
        sensors = SensorModel(**{k: values[k] for k in sensor_specs})
        self.backend_summary = f'{values["model"]} plant, N = {params.sections}'
        return SimulatedConveyor(params, values['model'], values['integration_step'], period,
                                 initial, sensors, values['linearization_alpha'],
                                 values['linearization_q'])


def _shutdown(node: SimulatorNode) -> None:
    interface = getattr(node, 'interface', None)
    if interface is not None:
        interface.stop()
        interface.backend.deactivate()


def main(args=None) -> int:
    return run(SimulatorNode, args, start=SimulatorNode.start,
               on_signal=lambda node: node.interface.halt(), on_exit=_shutdown)


if __name__ == '__main__':
    sys.exit(main())
