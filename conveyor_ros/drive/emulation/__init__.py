"""Emulated drives on a CAN bus, each driving a simulated plant: what both share (`base`), a
CiA 402 drive (`cia402`) and a VESC (`vesc`). Each uses its protocol's config, frame,
object-dictionary and state modules, never the protocol's master. No ROS imports."""
from __future__ import annotations

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation.base import DriveEmulator, make_plant
from conveyor_ros.drive.emulation.cia402 import (
    EMCY_CURRENT,
    EMCY_HEARTBEAT,
    EMCY_RPDO_TIMEOUT,
    EMCY_SYNC_LOSS,
    ERR_COMMUNICATION,
    ERR_CURRENT,
    ERR_GENERIC,
    Cia402DriveEmulator,
)
from conveyor_ros.drive.emulation.vesc import VescEmulator

__all__ = [
    'EMCY_CURRENT', 'EMCY_HEARTBEAT', 'EMCY_RPDO_TIMEOUT', 'EMCY_SYNC_LOSS', 'ERR_COMMUNICATION',
    'ERR_CURRENT',
    'ERR_GENERIC', 'Cia402DriveEmulator', 'DriveEmulator', 'VescEmulator', 'make_emulator',
    'make_plant',
]


def make_emulator(protocol: str, plant, bus_config: BusConfig, drive_config=None,
                  **kwargs) -> DriveEmulator:
    """'cia402' | 'vesc' -> an emulator on ``bus_config`` driving ``plant``."""
    if protocol == 'cia402':
        return Cia402DriveEmulator(plant, bus_config, drive_config, **kwargs)
    if protocol == 'vesc':
        return VescEmulator(plant, bus_config, drive_config, **kwargs)
    raise ValueError(f'parameter protocol={protocol!r} is not allowed: choose cia402 or vesc')
