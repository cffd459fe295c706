"""DroneCAN (UAVCAN v0) codec: the messages rtd exchanges with the ESCs, as ``can.Message`` frames.

* ``uavcan.equipment.esc.RawCommand`` (DTID 1030): normalised thruster commands, reversible scaling as
  ArduPilot's ESC_RV (``cmd = round(u * 8191)``, range [-8191, 8191]); `RawCommandEncoder` is the hot path;
* ``uavcan.protocol.NodeStatus`` (DTID 341) and ``uavcan.equipment.safety.ArmingStatus`` (DTID 1100);
* `TransferReceiver`: frame classification and transfer reassembly of received frames (esc.Status, DTID 1034).

All DSDL serialisation, the multi-frame split (tail byte, toggle bit, transfer id, transfer CRC seeded with
the data type signature) and the reassembly/validation of received transfers are done by the ``dronecan``
package (``dronecan.transport.Transfer`` / ``Frame`` / ``TransferManager``). Pure functions: no I/O here
(the bus is `wire.dronecan.bus`).

Importing ``dronecan`` costs ~0.3 s (it parses every DSDL file at import time, and pulls in pymavlink
through its drivers) and ``can`` ~0.1 s, so both are imported lazily on first use (`dronecan_module`,
`can_module`).
"""

from __future__ import annotations

import binascii
import time
from typing import Any, Iterable, Optional, Sequence

import numpy as np

RAW_COMMAND_DTID = 1030
ESC_STATUS_DTID = 1034
NODE_STATUS_DTID = 341
ARMING_STATUS_DTID = 1100

#: ArduPilot ESC_RV style reversible scaling: u in [-1, 1] <-> cmd in [-8191, 8191]
CMD_SCALE = 8191
#: ``int14[<=20] cmd``
MAX_ESC_INDEX = 19

PRIORITY_HIGHEST = 0
PRIORITY_HIGH = 8
PRIORITY_MEDIUM = 16
PRIORITY_LOW = 24
PRIORITY_LOWEST = 31

#: uavcan.protocol.NodeStatus ``health`` (uint2) and ``mode`` (uint3) values, as in its DSDL
HEALTH_OK, HEALTH_WARNING, HEALTH_ERROR, HEALTH_CRITICAL = 0, 1, 2, 3
MODE_OPERATIONAL, MODE_INITIALIZATION, MODE_MAINTENANCE, MODE_SOFTWARE_UPDATE, MODE_OFFLINE = 0, 1, 2, 3, 7
#: uavcan.equipment.safety.ArmingStatus ``status`` (uint8)
ARMING_DISARMED, ARMING_FULLY_ARMED = 0, 255

_dronecan_mod = None
_can_mod = None




def dronecan_module():
    """The ``dronecan`` package (with ``dronecan.transport``), imported on first use (slow import)."""
    global _dronecan_mod
    if _dronecan_mod is None:
        import dronecan  # noqa: PLC0415  (lazy on purpose, see module doc)
        import dronecan.transport  # noqa: F401,PLC0415

        _dronecan_mod = dronecan
    return _dronecan_mod


def can_module():
    """The ``can`` (python-can) package, imported on first use."""
    global _can_mod
    if _can_mod is None:
        import can  # noqa: PLC0415

        _can_mod = can
    return _can_mod


# --------------------------------------------------------------------------
# Pure encoding helpers
# --------------------------------------------------------------------------


def sanitize_commands(u) -> np.ndarray:
    """Float64 copy of ``u`` with non-finite entries set to 0 and clipped to [-1, 1]."""
    a = np.array(u, dtype=np.float64, copy=True).reshape(-1)
    a[~np.isfinite(a)] = 0.0
    np.clip(a, -1.0, 1.0, out=a)
    return a


def commands_to_raw(u, esc_indices: Optional[Sequence[int]] = None) -> list[int]:
    """RawCommand ``cmd`` array for normalised thruster commands ``u``.

    Thruster ``i`` goes to ``cmd[esc_indices[i]]`` (default ``i``); array
    slots no thruster maps to are 0. Non-finite inputs become 0, values are
    clipped to [-1, 1] and scaled by 8191 with rounding.
    """
    a = sanitize_commands(u)
    if esc_indices is None:
        esc_indices = range(a.size)
    esc_indices = list(esc_indices)
    if len(esc_indices) != a.size:
        raise ValueError(f"got {a.size} commands for {len(esc_indices)} ESC indices")
    raw = np.rint(a * CMD_SCALE).astype(np.int64)
    np.clip(raw, -CMD_SCALE, CMD_SCALE, out=raw)
    length = (max(esc_indices) + 1) if esc_indices else 0
    cmd = [0] * length
    for i, e in enumerate(esc_indices):
        cmd[e] = int(raw[i])
    return cmd


def check_node_id(node_id: int, priority: int) -> None:
    """ValueError unless ``node_id`` is a DroneCAN node id (1..127) and ``priority`` a priority (0..31)."""
    if not (1 <= int(node_id) <= 127):
        raise ValueError(f"node_id must be 1..127, got {node_id}")
    if not (0 <= int(priority) <= 31):
        raise ValueError(f"priority must be 0..31, got {priority}")


def check_esc_indices(esc_indices: Sequence[int]) -> list[int]:
    """The ESC indices as ints; ValueError on a duplicate or an index outside the RawCommand array (0..19)."""
    out = [int(e) for e in esc_indices]
    if len(set(out)) != len(out):
        raise ValueError(f"duplicate ESC index in {out}")
    for e in out:
        if not (0 <= e <= MAX_ESC_INDEX):
            raise ValueError(f"ESC index must be 0..{MAX_ESC_INDEX}, got {e}")
    return out


def transfer_to_messages(transfer) -> list:
    """``can.Message`` list (29-bit ids) for a ``dronecan.transport.Transfer``."""
    can = can_module()
    return [
        can.Message(arbitration_id=f.message_id, is_extended_id=True, data=bytes(f.bytes))
        for f in transfer.to_frames()
    ]


def encode_message_frames(payload, node_id: int, priority: int, transfer_id: int) -> list:
    """Frames of a broadcast transfer of the dronecan message object ``payload``."""
    check_node_id(node_id, priority)
    dc = dronecan_module()
    t = dc.transport.Transfer(
        transfer_id=int(transfer_id) % 32,
        source_node_id=int(node_id),
        payload=payload,
        transfer_priority=int(priority),
    )
    return transfer_to_messages(t)


def encode_raw_command_frames(
    u,
    node_id: int,
    priority: int,
    transfer_id: int,
    esc_indices: Optional[Sequence[int]] = None,
) -> list:
    """Encode thruster commands as one ``uavcan.equipment.esc.RawCommand`` transfer.

    Pure function: returns the list of ``can.Message`` (extended ids) making
    up the broadcast transfer from ``node_id`` with ``transfer_id % 32``.
    Up to 4 ESCs fit in one frame; more use a multi-frame transfer
    (CRC + toggle handled by ``dronecan.transport.Transfer.to_frames``).
    """
    if esc_indices is not None:
        esc_indices = check_esc_indices(esc_indices)
    cmd = commands_to_raw(u, esc_indices)
    if len(cmd) > MAX_ESC_INDEX + 1:
        raise ValueError(f"RawCommand carries at most {MAX_ESC_INDEX + 1} ESCs, got {len(cmd)}")
    dc = dronecan_module()
    msg = dc.uavcan.equipment.esc.RawCommand(cmd=cmd)
    return encode_message_frames(msg, node_id, priority, transfer_id)


def encode_node_status_frames(
    uptime_sec: int,
    node_id: int,
    priority: int,
    transfer_id: int,
    health: int = HEALTH_OK,
    mode: int = MODE_OPERATIONAL,
    vendor_status: int = 0,
) -> list:
    """Frames of one ``uavcan.protocol.NodeStatus`` broadcast (single frame)."""
    dc = dronecan_module()
    msg = dc.uavcan.protocol.NodeStatus(
        uptime_sec=max(0, int(uptime_sec)) & 0xFFFFFFFF,
        health=int(health) & 0x3,
        mode=int(mode) & 0x7,
        sub_mode=0,
        vendor_specific_status_code=int(vendor_status) & 0xFFFF,
    )
    return encode_message_frames(msg, node_id, priority, transfer_id)


def encode_arming_status_frames(armed: bool, node_id: int, priority: int, transfer_id: int) -> list:
    """Frames of one ``uavcan.equipment.safety.ArmingStatus`` broadcast (single frame): FULLY_ARMED or DISARMED."""
    dc = dronecan_module()
    msg = dc.uavcan.equipment.safety.ArmingStatus(status=ARMING_FULLY_ARMED if armed else ARMING_DISARMED)
    return encode_message_frames(msg, node_id, priority, transfer_id)


class RawCommandEncoder:
    """Fast encoder of ``uavcan.equipment.esc.RawCommand`` transfers for one
    fixed node id / priority / ESC mapping: the daemon's hot path.

    Produces byte-for-byte the frames :func:`encode_raw_command_frames`
    (dronecan's own serialiser and ``Transfer.to_frames``) produces, about ten
    times faster: the ``int14`` values are packed with integer arithmetic
    (DroneCAN v0 bit order: for each value its low byte, then its top six
    bits, MSB first; the ``cmd`` array is the last field, so its length is
    implicit), the transfer CRC is ``binascii.crc_hqx`` (CRC-16-CCITT, poly
    0x1021, no reflection) seeded with the data type's ``base_crc`` from
    dronecan, and the tail bytes follow ``Transfer.to_frames``. tests/unit/test_dronecan_codec.py
    and tests/e2e/test_e2e_can.py check the equivalence and decode the frames
    with dronecan's parser.

    ``frames(a, transfer_id)`` expects ``a`` already sanitised
    (:func:`sanitize_commands`): finite, in [-1, 1], one value per thruster.
    """

    def __init__(self, node_id: int, priority: int, esc_indices: Sequence[int]):
        check_node_id(node_id, priority)
        self.esc_indices = check_esc_indices(esc_indices)
        self.length = (max(self.esc_indices) + 1) if self.esc_indices else 0
        dc = dronecan_module()
        self.base_crc = dc.get_dronecan_data_type(dc.uavcan.equipment.esc.RawCommand()).base_crc
        self.can_id = (int(priority) << 24) | (RAW_COMMAND_DTID << 8) | int(node_id)
        self._Message = can_module().Message
        nbits = 14 * self.length
        self._pad = (-nbits) % 8
        self._nbytes = (nbits + self._pad) // 8
        # slot order of the cmd array; None = a slot no thruster uses (sent as 0)
        slot_of = {e: i for i, e in enumerate(self.esc_indices)}
        self._order = [slot_of.get(k) for k in range(self.length)]

    def payload(self, a) -> bytes:
        raw = np.rint(np.asarray(a, dtype=np.float64) * CMD_SCALE).astype(np.int64).tolist()
        bits = 0
        for i in self._order:
            x = (raw[i] & 0x3FFF) if i is not None else 0
            bits = (bits << 14) | ((x & 0xFF) << 6) | (x >> 8)
        return (bits << self._pad).to_bytes(self._nbytes, "big")

    def frames(self, a, transfer_id: int) -> list:
        tid = int(transfer_id) & 0x1F
        payload = self.payload(a)
        Message, can_id = self._Message, self.can_id
        if len(payload) <= 7:
            return [Message(arbitration_id=can_id, is_extended_id=True, data=payload + bytes((0xC0 | tid,)),
                            check=False)]
        crc = binascii.crc_hqx(payload, self.base_crc)
        buf = bytes((crc & 0xFF, crc >> 8)) + payload
        out = []
        n = len(buf)
        toggle = 0
        for off in range(0, n, 7):
            tail = (0x80 if off == 0 else 0) | (0x40 if off + 7 >= n else 0) | toggle | tid
            out.append(Message(arbitration_id=can_id, is_extended_id=True, data=buf[off:off + 7] + bytes((tail,)),
                               check=False))
            toggle ^= 0x20
        return out


# --------------------------------------------------------------------------
# Reception: frame filtering + transfer reassembly (dronecan machinery)
# --------------------------------------------------------------------------


class ReceiverCounters:
    """The frame counters of a `TransferReceiver` held as `self._rx`, as attributes of the owner."""

    @property
    def frames_rx(self) -> int:
        return self._rx.frames_rx

    @property
    def garbage_rx(self) -> int:
        return self._rx.garbage_rx

    @property
    def other_rx(self) -> int:
        return self._rx.other_rx


class TransferReceiver:
    """Feeds ``can.Message`` frames into dronecan's transfer reassembly.

    Frames are classified as:

    * garbage: not a DroneCAN frame (11-bit id, remote/FD frame, empty
      payload), a continuation frame with no transfer in progress, a
      transfer dronecan rejects (toggle, transfer id, start/end flags, CRC,
      payload too short) or one exceeding ``max_frames_per_transfer``;
    * other: well-formed frames of data types not in ``wanted_dtids``,
      service frames and anonymous frames (ignored without reassembly);
    * wanted: reassembled; a complete valid transfer is returned as a
      ``dronecan.transport.Transfer`` with its decoded ``payload``.

    Used by the daemon (``DroneCanOutput``) and by the SITL ESC emulation.
    """

    def __init__(
        self,
        wanted_dtids: Optional[Iterable[int]] = None,
        transfer_timeout_s: float = 1.0,
        max_frames_per_transfer: int = 64,
        max_active_transfers: int = 256,
    ):
        dc = dronecan_module()
        self._Frame = dc.transport.Frame
        self._Transfer = dc.transport.Transfer
        self._tm = dc.transport.TransferManager()
        self.wanted_dtids = None if wanted_dtids is None else frozenset(int(d) for d in wanted_dtids)
        self.transfer_timeout_s = float(transfer_timeout_s)
        self.max_frames_per_transfer = int(max_frames_per_transfer)
        self.max_active_transfers = int(max_active_transfers)
        self.frames_rx = 0
        self.garbage_rx = 0
        self.other_rx = 0
        self.error_frames_rx = 0
        self.transfers_rx = 0
        self.transfer_errors = 0
        self.last_error = ""

    def _garbage(self, why: str) -> None:
        self.garbage_rx += 1
        self.last_error = why

    def feed(self, msg) -> Optional[Any]:
        """Process one received frame; return a complete ``Transfer`` or None."""
        self.frames_rx += 1
        try:
            if getattr(msg, "is_error_frame", False):
                self.error_frames_rx += 1
                return None
            if (
                not getattr(msg, "is_extended_id", False)
                or getattr(msg, "is_remote_frame", False)
                or getattr(msg, "is_fd", False)
            ):
                self._garbage("not a classic 29-bit data frame")
                return None
            data = bytes(msg.data)
            if not (1 <= len(data) <= 8):
                self._garbage("bad payload length")
                return None
            can_id = int(msg.arbitration_id)
            if can_id < 0 or can_id >= (1 << 29):
                self._garbage("bad id")
                return None
            source = can_id & 0x7F
            if can_id & 0x80 or source == 0:
                self.other_rx += 1  # service or anonymous frame: not ours to reassemble
                return None
            dtid = (can_id >> 8) & 0xFFFF
            if self.wanted_dtids is not None and dtid not in self.wanted_dtids:
                self.other_rx += 1
                return None
            frame = self._Frame(can_id, data, ts_monotonic=getattr(msg, "timestamp", None))
            key = frame.transfer_key
            active = self._tm.active_transfers
            if not frame.start_of_transfer:
                if key not in active:
                    self._garbage("continuation frame without start")
                    return None
                if len(active[key]) >= self.max_frames_per_transfer:
                    self._tm.active_transfers.pop(key, None)
                    self._tm.active_transfer_timestamps.pop(key, None)
                    self._garbage("transfer too long")
                    return None
            elif key not in active and len(active) >= self.max_active_transfers:
                self.prune(max_age_s=0.0)  # flood of unterminated starts: drop them all
            frames = self._tm.receive_frame(frame)
            if frames is None:
                return None
            t = self._Transfer()
            try:
                t.from_frames(frames)
            except Exception as exc:  # dronecan TransferError, ValueError on short payload, ...
                self.transfer_errors += 1
                self._garbage(f"bad transfer: {exc}")
                return None
            self.transfers_rx += 1
            return t
        except Exception as exc:  # never let a malformed frame escape
            self._garbage(f"unexpected frame error: {exc!r}")
            return None

    def prune(self, max_age_s: Optional[float] = None) -> int:
        """Drop partial transfers older than ``max_age_s`` (default transfer_timeout_s).

        (dronecan's own ``TransferManager.remove_inactive_transfers`` deletes
        from the dict it iterates over, so it cannot be used.)
        """
        age = self.transfer_timeout_s if max_age_s is None else float(max_age_s)
        now = time.monotonic()  # TransferManager stamps with time.monotonic()
        ts = self._tm.active_transfer_timestamps
        dropped = 0
        for key in [k for k, t in ts.items() if now - t >= age]:
            self._tm.active_transfers.pop(key, None)
            ts.pop(key, None)
            dropped += 1
        return dropped

    @property
    def active_transfers(self) -> int:
        return len(self._tm.active_transfers)

