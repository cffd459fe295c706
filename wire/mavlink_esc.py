"""ESC_INFO (#290) and ESC_STATUS (#291) for pymavlink's common dialect.

Both messages are in MAVLink's common.xml, but marked work-in-progress there, and the common dialect
shipped with pymavlink (2.4.x) leaves WIP messages out: `pymavlink.dialects.v20.common` can neither
pack nor parse them. PX4 streams them and QGroundControl shows them, so rtd sends them for its ESC
telemetry. The two classes below are what pymavlink's own generator (``mavgen --lang=Python3
--wire-protocol=2.0``) emits for the common.xml definitions; `register` adds them to the common
dialect's ``mavlink_map`` so that ``MAVLink.decode`` (every `wire.mavlink.Link`, rtctl, the tests)
parses them like any other message. CRC_EXTRA 251 / 10 and payload lengths 46 / 57 bytes agree with
the C headers generated from common.xml (``MAVLINK_MSG_ID_ESC_INFO_CRC 251``,
``MAVLINK_MSG_ID_ESC_STATUS_CRC 10``), so ground stations that know the messages decode ours.

Imported (and registered) by `wire.mavlink`; no imports from `sitl`.
"""
from __future__ import annotations

import struct
from typing import Sequence

from pymavlink.dialects.v20 import common as _M

MAVLINK_MSG_ID_ESC_INFO = 290
MAVLINK_MSG_ID_ESC_STATUS = 291

# ESC_CONNECTION_TYPE
ESC_CONNECTION_TYPE_PPM = 0
ESC_CONNECTION_TYPE_SERIAL = 1
ESC_CONNECTION_TYPE_ONESHOT = 2
ESC_CONNECTION_TYPE_I2C = 3
ESC_CONNECTION_TYPE_CAN = 4
ESC_CONNECTION_TYPE_DSHOT = 5

# ESC_FAILURE_FLAGS (bitmask)
ESC_FAILURE_NONE = 0
ESC_FAILURE_OVER_CURRENT = 1
ESC_FAILURE_OVER_VOLTAGE = 2
ESC_FAILURE_OVER_TEMPERATURE = 4
ESC_FAILURE_OVER_RPM = 8
ESC_FAILURE_INCONSISTENT_CMD = 16
ESC_FAILURE_MOTOR_STUCK = 32
ESC_FAILURE_GENERIC = 64

INT16_MAX = 32767     # ESC_INFO.temperature: "not supplied by the ESC"


class MAVLink_esc_info_message(_M.MAVLink_message):
    """ESC information for lower rate streaming (failure flags, error counts, temperatures)."""

    id = MAVLINK_MSG_ID_ESC_INFO
    msgname = "ESC_INFO"
    fieldnames = ["index", "time_usec", "counter", "count", "connection_type", "info", "failure_flags",
                  "error_count", "temperature"]
    ordered_fieldnames = ["time_usec", "error_count", "counter", "failure_flags", "temperature", "index", "count",
                          "connection_type", "info"]
    fieldtypes = ["uint8_t", "uint64_t", "uint16_t", "uint8_t", "uint8_t", "uint8_t", "uint16_t", "uint32_t",
                  "int16_t"]
    fielddisplays_by_name = {"info": "bitmask", "failure_flags": "bitmask"}
    fieldenums_by_name = {"connection_type": "ESC_CONNECTION_TYPE", "failure_flags": "ESC_FAILURE_FLAGS"}
    fieldunits_by_name = {"time_usec": "us", "temperature": "cdegC"}
    native_format = bytearray(b"<QIHHhBBBB")
    orders = [5, 0, 2, 6, 7, 8, 3, 1, 4]
    lengths = [1, 4, 1, 4, 4, 1, 1, 1, 1]
    array_lengths = [0, 4, 0, 4, 4, 0, 0, 0, 0]
    crc_extra = 251
    unpacker = struct.Struct("<Q4IH4H4hBBBB")
    instance_field = "index"
    instance_offset = 42

    def __init__(self, index: int, time_usec: int, counter: int, count: int, connection_type: int, info: int,
                 failure_flags: Sequence[int], error_count: Sequence[int], temperature: Sequence[int]):
        _M.MAVLink_message.__init__(self, MAVLink_esc_info_message.id, MAVLink_esc_info_message.msgname)
        self._fieldnames = MAVLink_esc_info_message.fieldnames
        self._instance_field = MAVLink_esc_info_message.instance_field
        self._instance_offset = MAVLink_esc_info_message.instance_offset
        self.index = index
        self.time_usec = time_usec
        self.counter = counter
        self.count = count
        self.connection_type = connection_type
        self.info = info
        self.failure_flags = failure_flags
        self.error_count = error_count
        self.temperature = temperature

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, self.error_count[0], self.error_count[1], self.error_count[2], self.error_count[3],
            self.counter, self.failure_flags[0], self.failure_flags[1], self.failure_flags[2],
            self.failure_flags[3], self.temperature[0], self.temperature[1], self.temperature[2],
            self.temperature[3], self.index, self.count, self.connection_type, self.info),
            force_mavlink1=force_mavlink1)


class MAVLink_esc_status_message(_M.MAVLink_message):
    """ESC information for higher rate streaming (rpm, voltage, current)."""

    id = MAVLINK_MSG_ID_ESC_STATUS
    msgname = "ESC_STATUS"
    fieldnames = ["index", "time_usec", "rpm", "voltage", "current"]
    ordered_fieldnames = ["time_usec", "rpm", "voltage", "current", "index"]
    fieldtypes = ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    fielddisplays_by_name: dict = {}
    fieldenums_by_name: dict = {}
    fieldunits_by_name = {"time_usec": "us", "rpm": "rpm", "voltage": "V", "current": "A"}
    native_format = bytearray(b"<QiffB")
    orders = [4, 0, 1, 2, 3]
    lengths = [1, 4, 4, 4, 1]
    array_lengths = [0, 4, 4, 4, 0]
    crc_extra = 10
    unpacker = struct.Struct("<Q4i4f4fB")
    instance_field = "index"
    instance_offset = 56

    def __init__(self, index: int, time_usec: int, rpm: Sequence[int], voltage: Sequence[float],
                 current: Sequence[float]):
        _M.MAVLink_message.__init__(self, MAVLink_esc_status_message.id, MAVLink_esc_status_message.msgname)
        self._fieldnames = MAVLink_esc_status_message.fieldnames
        self._instance_field = MAVLink_esc_status_message.instance_field
        self._instance_offset = MAVLink_esc_status_message.instance_offset
        self.index = index
        self.time_usec = time_usec
        self.rpm = rpm
        self.voltage = voltage
        self.current = current

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, self.rpm[0], self.rpm[1], self.rpm[2], self.rpm[3], self.voltage[0], self.voltage[1],
            self.voltage[2], self.voltage[3], self.current[0], self.current[1], self.current[2], self.current[3],
            self.index), force_mavlink1=force_mavlink1)


for _cls in (MAVLink_esc_info_message, MAVLink_esc_status_message):
    setattr(_cls, "name", _M.mavlink_msg_deprecated_name_property())


def register(dialect=_M) -> None:
    """Make `dialect` (default: pymavlink's common) parse ESC_INFO / ESC_STATUS. Idempotent; a dialect that
    already defines the messages (a newer pymavlink) keeps its own classes."""
    for cls in (MAVLink_esc_info_message, MAVLink_esc_status_message):
        dialect.mavlink_map.setdefault(cls.id, cls)
