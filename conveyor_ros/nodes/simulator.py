"""``ros2 run conveyor_ros simulator``: the conveyor plant in real time behind the shared
conveyor interface (its core: ``node_core``)."""
from __future__ import annotations

import sys

from rclpy.node import Node

from ..plant.backend import SensorModel, SimulatedConveyor
from ..plant.parameters import PlantParameters
from ..plant.simulation import SimulationSettings
from .node_core import ConveyorNodeCore
from .params import declare_settings
from .run import run

#: every setting of the simulator node beyond the shared interface's; all are read-only (the
#: plant is built from them once)
SIMULATOR_SETTINGS = (SimulationSettings, PlantParameters, SensorModel)

class SimulatorNode(Node):
    NODE_NAME = 'conveyor_simulator'

    def __init__(self, **node_options):
        super().__init__(self.NODE_NAME, **node_options)
        # a travel-limit fault ends once the load is back inside (the belt's springs, a
        # ~/reset): the simulator has no ~/recover
        self.core = ConveyorNodeCore(self, self._make_backend, travel_limit_clears_inside=True)

    def start(self) -> None:
        """Run the plant (after construction, so that a signal meanwhile finds a whole node)."""
        self.core.prepare()
        self.core.backend.activate()
        self.core.start()
        s = self.core.settings
        self.get_logger().info(
            f'{self.backend_summary} at {s.rate_hz:g} Hz, voltage_limit {s.voltage_limit:g} V, '
            f'command_timeout {s.command_timeout:g} s')

    def _make_backend(self, period: float) -> SimulatedConveyor:
        simulation = declare_settings(self, SimulationSettings)
        params = declare_settings(self, PlantParameters)
        sensors = declare_settings(self, SensorModel)
        initial = simulation.initial_state()
        initial.vector(params.sections, 3 * params.sections + 6)  # validates the lengths
        self.backend_summary = f'{simulation.model} plant, N = {params.sections}' + (
            f', actuation_delay {simulation.actuation_delay} periods'
            if simulation.actuation_delay else '')
        return SimulatedConveyor(params, simulation.model, simulation.integration_step, period,
                                 initial, sensors, simulation.linearization_alpha,
                                 simulation.linearization_q, simulation.actuation_delay)


def _shutdown(node: SimulatorNode) -> None:
    core = getattr(node, 'core', None)
    if core is not None:
        core.stop()
        core.backend.deactivate()


def main(args=None) -> int:
    # the events executor: at 1 kHz commands the Python one's wait set, rebuilt per message,
    # cost the simulator up to a third more CPU and held the GIL its loop waited for
    # (docs/benchmarks.md, "CPU at 1 kHz"). The driver keeps the Python one: with the events
    # one, a fresh-clone run's 1 kHz VESC drive records fell below test_twin_can's floor
    return run(SimulatorNode, args, start=SimulatorNode.start,
               on_signal=lambda node: node.core.halt(), on_exit=_shutdown, executor='events')


if __name__ == '__main__':
    sys.exit(main())
