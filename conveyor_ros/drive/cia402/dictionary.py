"""The drive's object dictionary: loaded from its EDS, completed with the configured objects,
and a physical value in counts as an object holds it. Shared by the master and the emulated drive.
No ROS imports."""
from __future__ import annotations

import struct

import canopen
from canopen import objectdictionary as od

from conveyor_ros.drive.cia402.config import DATA_TYPES, Cia402Config, EdsError

_TYPE_NAMES = {code: name for name, code in DATA_TYPES.items()}


#: configured objects a master writes (the rest it reads)
_WRITTEN = ('voltage', 'target_torque', 'mode', 'max_torque')


def load_dictionary(config: Cia402Config, objects: dict | None = None
                    ) -> tuple[od.ObjectDictionary, dict[str, od.ODVariable]]:
    """The drive's object dictionary from its EDS, with every configured object (``objects``,
    default ``config.objects()``; added where the EDS lacks it). Raises EdsError, one line
    naming drive.eds_file, never a traceback."""
    path = config.eds  # EdsError when the default is missing
    wanted = config.objects() if objects is None else objects
    try:
        dictionary = canopen.import_od(path, config.node_id)
        objects = {name: ensure_object(dictionary, index, sub, dtype, f'{name} (config)',
                                       'rw' if name in _WRITTEN else 'ro')
                   for name, (index, sub, dtype) in wanted.items()}
    except Exception as exc:  # noqa: BLE001 - canopen's parsers raise anything on a bad file
        detail = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise EdsError(f'cannot use EDS {path!r} (drive.eds_file) for node {config.node_id}: '
                       f'{detail}') from exc
    return dictionary, objects


def ensure_object(dictionary: od.ObjectDictionary, index: int, subindex: int, data_type: str,
                  name: str, access: str) -> od.ODVariable:
    """The object at index:subindex; added from the config when the EDS lacks it.

    Raises ValueError when the EDS has it with another data type than configured.
    """
    code = DATA_TYPES[data_type]
    try:
        obj = dictionary[index]
    except KeyError:
        obj = None
    if isinstance(obj, od.ODVariable) and subindex == 0:
        var = obj
    elif obj is not None and not isinstance(obj, od.ODVariable):
        var = obj[subindex] if subindex in obj else None
    else:
        var = None
    if var is not None:
        if var.data_type != code:
            raise ValueError(f'object 0x{index:04X}:{subindex:02X} is '
                             f'{_TYPE_NAMES.get(var.data_type, hex(var.data_type))} in the EDS, '
                             f'not the configured {data_type}')
        return var
    var = od.ODVariable(name, index, subindex)
    var.data_type = code
    var.access_type = access
    var.pdo_mappable = True
    if subindex == 0 and obj is None:
        dictionary.add_object(var)
    else:
        if obj is None:
            obj = od.ODRecord(name, index)
            count = od.ODVariable('Highest sub-index supported', index, 0)
            count.data_type = od.UNSIGNED8
            count.access_type = 'const'
            count.default = subindex
            obj.add_member(count)
            dictionary.add_object(obj)
        obj.add_member(var)
    return var


class CountCodec:
    """A physical value already in counts -> what the object can hold (rounded, clamped), with
    the object's limits worked out once (the master encodes its command every period)."""

    def __init__(self, var: od.ODVariable):
        self.real = var.data_type in od.FLOAT_TYPES
        bits = len(var)
        if var.data_type in od.SIGNED_TYPES:
            self.lo, self.hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        else:
            self.lo, self.hi = 0, (1 << bits) - 1

    def encode(self, value: float) -> int | float:
        if self.real:
            return float(value)
        return int(min(max(round(value), self.lo), self.hi))


def encode_count(var: od.ODVariable, value: float) -> int | float:
    """A physical value already in counts -> what the object can hold (rounded, clamped)."""
    return CountCodec(var).encode(value)


#: struct codes of the object data types a PDO of ours may map
_STRUCT_CODES = {od.INTEGER8: 'b', od.INTEGER16: 'h', od.INTEGER32: 'i', od.UNSIGNED8: 'B',
                 od.UNSIGNED16: 'H', od.UNSIGNED32: 'I', od.REAL32: 'f'}


def struct_format(data_type: str) -> str:
    """The little-endian struct format of a configurable data type ('INTEGER16' -> '<h'): an
    object read or written over SDO as raw bytes."""
    return '<' + _STRUCT_CODES[DATA_TYPES[data_type]]


def pdo_struct(pdo_map) -> struct.Struct | None:
    """The PDO's data as one little-endian struct of its mapped objects, back to back, or None
    where the mapping is not that (bit fields, other types). Built once at configure: the
    control loop, the receive thread and the emulated drive pack and unpack frames with it
    instead of canopen's per-variable PDO machinery, which costs tens of microseconds a frame."""
    fmt, offset = '<', 0
    for var in pdo_map:
        code = _STRUCT_CODES.get(var.od.data_type)
        if code is None or var.offset != offset or var.length != 8 * struct.calcsize('<' + code):
            return None
        fmt += code
        offset += var.length
    packer = struct.Struct(fmt)
    return packer if packer.size == len(pdo_map.data) else None
