"""CANopen CiA 402 drive: settings (`config`), the object dictionary (`dictionary`), a canopen
network on a `DriveBus` (`network`), the CiA 402 state machine's tables (`state`) and the master
(`master`: `Cia402Protocol`, composed of `configure`, `torque_mode`, `state_machine`, `cyclic`
and `supervision`). The emulated drive (`conveyor_ros.drive.emulation.cia402`) shares all but
the master. No ROS imports."""
from conveyor_ros.drive.cia402.config import (
    DATA_TYPES,
    EDS_NAME,
    Cia402Config,
    EdsError,
    default_eds_path,
    eds_candidates,
)
from conveyor_ros.drive.cia402.dictionary import encode_count, ensure_object, load_dictionary
from conveyor_ros.drive.cia402.master import Cia402Protocol
from conveyor_ros.drive.cia402.network import BusNetwork
from conveyor_ros.drive.cia402.state import (
    CW_FAULT_RESET,
    FAULT_STATES,
    OFF_STATES,
    controlword_command,
    statusword_state,
)

__all__ = [
    'CW_FAULT_RESET', 'DATA_TYPES', 'EDS_NAME', 'FAULT_STATES', 'OFF_STATES', 'BusNetwork',
    'Cia402Config', 'Cia402Protocol', 'EdsError', 'controlword_command', 'default_eds_path',
    'eds_candidates', 'encode_count', 'ensure_object', 'load_dictionary', 'statusword_state',
]
