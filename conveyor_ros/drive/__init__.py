"""Layer 2: CAN motor drives behind `conveyor_ros.hardware.ConveyorBackend`. No ROS imports.

* `bus` - `DriveBus`: python-can bus, receive thread, error frames, ENOBUFS retry, reopen.
* `protocol` - `DriveProtocol` (one small interface) and self-describing config dataclasses.
* `cia402` - CANopen CiA 402 drive via ``canopen``; `vesc` - VESC CAN protocol.
* `backend` - `CanDriveBackend` and the `make_backend(protocol, bus_config, drive_config)` factory.
* `emulator`, `emulator_cli` - emulated drives driving the plant; `testing` - test rigs.
"""
