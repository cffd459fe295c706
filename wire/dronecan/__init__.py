"""Thruster commands over CAN: DroneCAN (UAVCAN v0) on top of python-can (docs/can.md).

* `wire.dronecan.codec`: DTIDs, scaling, RawCommand / NodeStatus / ArmingStatus frames, transfer reassembly
  (pure, no I/O);
* `wire.dronecan.bus`: a python-can bus opened from settings, reopened after failures, and the python-can slcan
  backend's workarounds (`CanBus`);
* `wire.dronecan.settings`: the daemon's ``[can]`` table (`parse_can_table` -> `CanSettings`);
* `wire.dronecan.esc`: the ESC output device (`DroneCanOutput`, `EscStatus`, `make_output`).

This package re-exports the names daemon/ and sitl/ use. Importing it imports neither ``dronecan`` nor ``can``
(both are slow imports, done on first use), so a daemon configured without a CAN output does not pay for them.
It ships to vehicles: it must not import anything from ``sitl``.
"""

from .bus import CanBus
from .codec import (
    ARMING_DISARMED,
    ARMING_FULLY_ARMED,
    ARMING_STATUS_DTID,
    CMD_SCALE,
    ESC_STATUS_DTID,
    HEALTH_CRITICAL,
    HEALTH_ERROR,
    HEALTH_OK,
    HEALTH_WARNING,
    MAX_ESC_INDEX,
    MODE_INITIALIZATION,
    MODE_MAINTENANCE,
    MODE_OFFLINE,
    MODE_OPERATIONAL,
    MODE_SOFTWARE_UPDATE,
    NODE_STATUS_DTID,
    PRIORITY_HIGH,
    PRIORITY_HIGHEST,
    PRIORITY_LOW,
    PRIORITY_LOWEST,
    PRIORITY_MEDIUM,
    RAW_COMMAND_DTID,
    RawCommandEncoder,
    ReceiverCounters,
    TransferReceiver,
    can_module,
    check_esc_indices,
    check_node_id,
    commands_to_raw,
    dronecan_module,
    encode_arming_status_frames,
    encode_message_frames,
    encode_node_status_frames,
    encode_raw_command_frames,
    sanitize_commands,
    transfer_to_messages,
)
from .esc import DroneCanOutput, EscState, EscStatus, make_output
from .settings import BUS_KEYS, CAN_KEYS, POLL_BUDGET_S, CanSettings, parse_can_table

__all__ = [
    "ARMING_DISARMED", "ARMING_FULLY_ARMED", "ARMING_STATUS_DTID", "MODE_INITIALIZATION", "MODE_MAINTENANCE",
    "MODE_OFFLINE", "MODE_SOFTWARE_UPDATE", "encode_arming_status_frames",
    "BUS_KEYS", "CAN_KEYS", "CMD_SCALE", "ESC_STATUS_DTID", "HEALTH_CRITICAL", "HEALTH_ERROR", "HEALTH_OK",
    "HEALTH_WARNING", "MAX_ESC_INDEX", "MODE_OPERATIONAL", "NODE_STATUS_DTID", "POLL_BUDGET_S", "PRIORITY_HIGH",
    "PRIORITY_HIGHEST", "PRIORITY_LOW", "PRIORITY_LOWEST", "PRIORITY_MEDIUM", "RAW_COMMAND_DTID", "CanBus",
    "CanSettings", "DroneCanOutput", "EscState", "EscStatus", "RawCommandEncoder", "ReceiverCounters",
    "TransferReceiver", "can_module", "check_esc_indices", "check_node_id", "commands_to_raw", "dronecan_module",
    "encode_message_frames", "encode_node_status_frames", "encode_raw_command_frames", "make_output",
    "parse_can_table", "sanitize_commands", "transfer_to_messages",
]
