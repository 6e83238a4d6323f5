"""Layer 2: CAN motor drives behind `conveyor_ros.backend.ConveyorBackend`. No ROS imports.

* `bus` - `DriveBus`: python-can bus, receive thread, error frames, ENOBUFS retry, reopen.
* `protocol` - `DriveProtocol` (one small interface) and self-describing config dataclasses.
* `cia402` - CANopen CiA 402 drive via ``canopen`` (config, object dictionary, network, state
  machine tables, master); `vesc` - VESC CAN protocol (config, frames, master).
* `backend` - `CanDriveBackend` and the `make_backend(protocol, bus_config, drive_config)` factory.
* `emulation` - emulated drives driving the plant, one module per protocol, beside the masters
  (they share the protocols' config / frame / state modules, never a master); `emulator_cli` -
  the ``drive_emulator`` executable. (The test rigs and the `FaultInjector` bus double live in
  test/helpers/drive_rigs.py, outside the package.)
"""
