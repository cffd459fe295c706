"""Thruster commands over CAN: DroneCAN (UAVCAN v0) on top of python-can.

Daemon side of the CAN link to the ESCs:

* ``uavcan.equipment.esc.RawCommand`` (DTID 1030) broadcast with the
  normalised thruster commands, reversible scaling as ArduPilot's ESC_RV
  (``cmd = round(u * 8191)``, range [-8191, 8191]);
* ``uavcan.protocol.NodeStatus`` (DTID 341) at 1 Hz;
* reception and decoding of ``uavcan.equipment.esc.Status`` (DTID 1034) into
  a per-thruster status report.

All DSDL serialisation, the multi-frame split (tail byte, toggle bit,
transfer id, transfer CRC seeded with the data type signature) and the
reassembly/validation of received transfers are done by the ``dronecan``
package (``dronecan.transport.Transfer`` / ``Frame`` / ``TransferManager``);
this module only moves ``can.Message`` objects in and out of it, keeps the
transfer-id counters and adds bookkeeping (timeouts, counters, link state).

Importing ``dronecan`` costs ~0.3 s (it parses every DSDL file at import
time, and pulls in pymavlink through its drivers) and ``can`` ~0.1 s, so both
are imported lazily on first use: importing this module stays cheap for a
daemon that is configured without a CAN output.

This module ships to vehicles: it must not import anything from ``sitl``.
"""

from __future__ import annotations

import binascii
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Optional, Sequence

import numpy as np

log = logging.getLogger(__name__)

RAW_COMMAND_DTID = 1030
ESC_STATUS_DTID = 1034
NODE_STATUS_DTID = 341

#: ArduPilot ESC_RV style reversible scaling: u in [-1, 1] <-> cmd in [-8191, 8191]
CMD_SCALE = 8191
#: ``int14[<=20] cmd``
MAX_ESC_INDEX = 19

PRIORITY_HIGHEST = 0
PRIORITY_HIGH = 8
PRIORITY_MEDIUM = 16
PRIORITY_LOW = 24
PRIORITY_LOWEST = 31

HEALTH_OK, HEALTH_WARNING, HEALTH_ERROR, HEALTH_CRITICAL = 0, 1, 2, 3
MODE_OPERATIONAL = 0

_dronecan_mod = None
_can_mod = None


def _dronecan():
    """The ``dronecan`` package, imported on first use (slow import)."""
    global _dronecan_mod
    if _dronecan_mod is None:
        import dronecan  # noqa: PLC0415  (lazy on purpose, see module doc)
        import dronecan.transport  # noqa: F401,PLC0415

        _dronecan_mod = dronecan
    return _dronecan_mod


def _can():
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


def _check_ids(node_id: int, priority: int) -> None:
    if not (1 <= int(node_id) <= 127):
        raise ValueError(f"node_id must be 1..127, got {node_id}")
    if not (0 <= int(priority) <= 31):
        raise ValueError(f"priority must be 0..31, got {priority}")


def _check_esc_indices(esc_indices: Sequence[int]) -> list[int]:
    out = [int(e) for e in esc_indices]
    if len(set(out)) != len(out):
        raise ValueError(f"duplicate ESC index in {out}")
    for e in out:
        if not (0 <= e <= MAX_ESC_INDEX):
            raise ValueError(f"ESC index must be 0..{MAX_ESC_INDEX}, got {e}")
    return out


def transfer_to_messages(transfer) -> list:
    """``can.Message`` list (29-bit ids) for a ``dronecan.transport.Transfer``."""
    can = _can()
    return [
        can.Message(arbitration_id=f.message_id, is_extended_id=True, data=bytes(f.bytes))
        for f in transfer.to_frames()
    ]


def encode_message_frames(payload, node_id: int, priority: int, transfer_id: int) -> list:
    """Frames of a broadcast transfer of the dronecan message object ``payload``."""
    _check_ids(node_id, priority)
    dc = _dronecan()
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
        esc_indices = _check_esc_indices(esc_indices)
    cmd = commands_to_raw(u, esc_indices)
    if len(cmd) > MAX_ESC_INDEX + 1:
        raise ValueError(f"RawCommand carries at most {MAX_ESC_INDEX + 1} ESCs, got {len(cmd)}")
    dc = _dronecan()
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
    dc = _dronecan()
    msg = dc.uavcan.protocol.NodeStatus(
        uptime_sec=max(0, int(uptime_sec)) & 0xFFFFFFFF,
        health=int(health) & 0x3,
        mode=int(mode) & 0x7,
        sub_mode=0,
        vendor_specific_status_code=int(vendor_status) & 0xFFFF,
    )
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
    dronecan, and the tail bytes follow ``Transfer.to_frames``. tests/test_can.py
    and tests/test_e2e_can.py check the equivalence and decode the frames
    with dronecan's parser.

    ``frames(a, transfer_id)`` expects ``a`` already sanitised
    (:func:`sanitize_commands`): finite, in [-1, 1], one value per thruster.
    """

    def __init__(self, node_id: int, priority: int, esc_indices: Sequence[int]):
        _check_ids(node_id, priority)
        self.esc_indices = _check_esc_indices(esc_indices)
        self.length = (max(self.esc_indices) + 1) if self.esc_indices else 0
        dc = _dronecan()
        self.base_crc = dc.get_dronecan_data_type(dc.uavcan.equipment.esc.RawCommand()).base_crc
        self.can_id = (int(priority) << 24) | (RAW_COMMAND_DTID << 8) | int(node_id)
        self._Message = _can().Message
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
        dc = _dronecan()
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


# --------------------------------------------------------------------------
# Daemon output
# --------------------------------------------------------------------------


_STATUS_FIELDS = (
    "rpm",
    "current",
    "voltage",
    "temperature",
    "error_count",
    "power_rating_pct",
)


class DroneCanOutput(ReceiverCounters):
    """Thruster command output + ESC telemetry over a DroneCAN bus.

    Parameters
    ----------
    bus_kwargs:
        ``can.Bus(**bus_kwargs)`` arguments, e.g.
        ``{"interface": "slcan", "channel": "socket://127.0.0.1:PORT",
        "bitrate": 1000000, "sleep_after_open": 0}`` or
        ``{"interface": "socketcan", "channel": "can0"}``.
        Required unless ``bus`` is given; also used to reopen the bus.
    node_id:
        Our DroneCAN node id (1..127).
    priority:
        DroneCAN transfer priority of RawCommand (0 highest .. 31 lowest).
    esc_indices:
        ESC index (position in the RawCommand ``cmd`` array and the
        ``esc_index`` of Status messages) of each thruster. Default 0..n-1
        with n = ``n_thrusters`` or the length of the first command vector.
    n_thrusters:
        Number of thrusters when ``esc_indices`` is not given.
    bus:
        An already-open python-can bus (tests). It is never reopened; the
        link comes back to ``link_ok`` on the next successful operation.
    node_status_priority:
        Priority of the 1 Hz NodeStatus broadcast.
    reopen_interval_s:
        Minimum time between two reopen attempts after a bus failure.
    background_reopen:
        Reopen attempts run in a helper thread so that a slow open (USB
        adapter, ``sleep_after_open``) never stalls the control loop.
    send_timeout_s:
        Timeout handed to ``bus.send``.
    max_frames_per_poll, max_poll_s:
        Bounds of one ``poll()`` call (frames decoded, wall time spent
        reading pending input); what is left is read by the next call.
    clock:
        Monotonic clock used when ``now_s`` is not passed and for reopen
        pacing (default ``time.monotonic``). ``now_s`` given to ``poll`` /
        ``tick`` / ``status_report`` must be on the same clock.

    Never raises on bus trouble: failures are counted (``bus_errors``),
    ``link_ok`` goes False with ``link_reason`` and, with ``bus_kwargs``, the
    bus is reopened at most every ``reopen_interval_s``.
    """

    def __init__(
        self,
        bus_kwargs: Optional[dict] = None,
        node_id: int = 10,
        priority: int = PRIORITY_HIGH,
        esc_indices: Optional[Sequence[int]] = None,
        *,
        n_thrusters: Optional[int] = None,
        bus: Any = None,
        node_status_priority: int = PRIORITY_LOW,
        reopen_interval_s: float = 1.0,
        background_reopen: bool = True,
        send_timeout_s: float = 0.01,
        max_frames_per_poll: int = 1000,
        max_poll_s: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
    ):
        _check_ids(node_id, priority)
        _check_ids(node_id, node_status_priority)
        if bus is None and bus_kwargs is None:
            raise ValueError("need bus_kwargs or an open bus")
        self.bus_kwargs = dict(bus_kwargs) if bus_kwargs is not None else None
        self.node_id = int(node_id)
        self.priority = int(priority)
        self.node_status_priority = int(node_status_priority)
        self.reopen_interval_s = float(reopen_interval_s)
        self.background_reopen = bool(background_reopen)
        self.send_timeout_s = send_timeout_s
        self.max_frames_per_poll = int(max_frames_per_poll)
        self.max_poll_s = float(max_poll_s)
        self.max_poll_iterations = 100000
        self._clock = clock

        self.esc_indices: Optional[list[int]] = None
        if esc_indices is not None:
            self._set_esc_indices(esc_indices)
        elif n_thrusters is not None:
            self._set_esc_indices(range(int(n_thrusters)))

        # NodeStatus contents (the daemon may change health / vendor_status)
        self.health = HEALTH_OK
        self.mode = MODE_OPERATIONAL
        self.vendor_status = 0

        self._rx = TransferReceiver(wanted_dtids=(ESC_STATUS_DTID,))
        self._tid_raw = 0
        self._tid_ns = 0
        self._t0: Optional[float] = None
        self._ns_due: Optional[float] = None
        self.last_u: Optional[np.ndarray] = None

        # counters
        self.frames_sent = 0
        self.transfers_sent = 0
        self.send_failures = 0
        self.bus_errors = 0
        self.reopen_attempts = 0
        self.reopens = 0
        self.status_rx = 0
        self.status_unknown_esc = 0

        self._status: dict[int, dict] = {}  # thruster -> latest decoded status
        self._reported_err: dict[int, int] = {}

        self.settings = None  # CanSettings, when built by make_output()
        self.link_ok = False
        self.link_reason = "not opened"
        self._owns_bus = bus is None
        self._bus = None
        self._closed = False
        self._last_reopen_try = -math.inf
        self._reopen_lock = threading.Lock()
        self._reopen_thread: Optional[threading.Thread] = None
        self._reopen_result: Optional[tuple] = None

        if bus is not None:
            self._bus = bus
            self.link_ok = True
            self.link_reason = ""
        else:
            self._last_reopen_try = self._clock()
            self.reopen_attempts += 1
            try:
                self._bus = _read_ahead(_can().Bus(**self.bus_kwargs))
                self.link_ok = True
                self.link_reason = ""
            except Exception as exc:
                self.bus_errors += 1
                self._link_down(f"open: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------ config
    def _set_esc_indices(self, esc_indices: Iterable[int]) -> None:
        self.esc_indices = _check_esc_indices(list(esc_indices))
        self._esc_to_thruster = {e: i for i, e in enumerate(self.esc_indices)}
        self._encoder = RawCommandEncoder(self.node_id, self.priority, self.esc_indices)

    @property
    def n_thrusters(self) -> int:
        return 0 if self.esc_indices is None else len(self.esc_indices)

    # ------------------------------------------------------------ link management
    def _link_down(self, reason: str) -> None:
        if self.link_ok or reason != self.link_reason:
            log.warning("CAN link down: %s", reason)
        self.link_ok = False
        self.link_reason = reason

    def _drop_bus(self, background: bool = False) -> None:
        bus, self._bus = self._bus, None
        if bus is None:
            return
        if background:
            # a dead bus can take a while to shut down (pyserial's socket://
            # close() sleeps 0.3 s): do not stall the control loop for it
            threading.Thread(target=_shutdown_bus, args=(bus,), name="can-drop", daemon=True).start()
        else:
            _shutdown_bus(bus)

    def _on_bus_error(self, exc: BaseException, where: str) -> None:
        self.bus_errors += 1
        self._link_down(f"{where}: {type(exc).__name__}: {exc}")
        if self._owns_bus:
            self._drop_bus(background=True)

    def _reopen_worker(self) -> None:
        try:
            bus = _read_ahead(_can().Bus(**self.bus_kwargs))
            result = (bus, None)
        except Exception as exc:
            result = (None, exc)
        with self._reopen_lock:
            if self._closed:
                if result[0] is not None:
                    _shutdown_bus(result[0])
                return
            self._reopen_result = result

    def _collect_reopen(self) -> None:
        with self._reopen_lock:
            result, self._reopen_result = self._reopen_result, None
        if result is None:
            return
        bus, exc = result
        if bus is not None:
            self._bus = bus
            self.reopens += 1
            self.link_ok = True
            self.link_reason = ""
            log.info("CAN link reopened")
        else:
            self.bus_errors += 1
            self._link_down(f"reopen: {type(exc).__name__}: {exc}")

    def _service_link(self) -> bool:
        """Pick up a finished reopen, start a new one when due. True if a bus is open."""
        if self._closed:
            return False
        if self._bus is not None:
            return True
        if not self._owns_bus:
            return False
        self._collect_reopen()
        if self._bus is not None:
            return True
        if self._reopen_thread is not None and self._reopen_thread.is_alive():
            return False
        now = self._clock()
        if now - self._last_reopen_try < self.reopen_interval_s:
            return False
        self._last_reopen_try = now
        self.reopen_attempts += 1
        if self.background_reopen:
            self._reopen_thread = threading.Thread(
                target=self._reopen_worker, name="can-reopen", daemon=True
            )
            self._reopen_thread.start()
            return False
        self._reopen_worker()
        self._collect_reopen()
        return self._bus is not None

    def _send_frames(self, frames: list) -> bool:
        if not self._service_link():
            self.send_failures += 1
            return False
        try:
            bus = self._bus
            port = getattr(bus, "serialPortOrig", None)
            if port is not None and len(frames) > 1 and type(bus).__name__ == "slcanBus":
                _slcan_write(port, frames, self.send_timeout_s)
                self.frames_sent += len(frames)
            else:
                for m in frames:
                    bus.send(m, timeout=self.send_timeout_s)
                    self.frames_sent += 1
        except Exception as exc:  # can.CanError, OSError, serial errors, driver bugs
            self.send_failures += 1
            self._on_bus_error(exc, "send")
            return False
        self.transfers_sent += 1
        if not self.link_ok:
            self.link_ok = True
            self.link_reason = ""
        return True

    # ------------------------------------------------------------ public API
    def send_commands(self, u) -> bool:
        """Broadcast one RawCommand with the normalised thruster commands ``u``.

        Non-finite entries are sent as 0 and values are clipped to [-1, 1].
        Returns True if all frames of the transfer were handed to the bus.
        Raises ValueError only if ``len(u)`` does not match the thruster count.
        """
        a = sanitize_commands(u)
        if self.esc_indices is None:
            self._set_esc_indices(range(a.size))
        if a.size != len(self.esc_indices):
            raise ValueError(f"got {a.size} commands, configured for {len(self.esc_indices)} thrusters")
        frames = self._encoder.frames(a, self._tid_raw)   # == encode_raw_command_frames(), faster
        self._tid_raw = (self._tid_raw + 1) % 32
        self.last_u = a
        return self._send_frames(frames)

    def tick(self, now_s: Optional[float] = None) -> bool:
        """Housekeeping from the daemon loop: 1 Hz NodeStatus, link reopen, stale
        partial transfers. Returns True if a NodeStatus was sent."""
        now = self._clock() if now_s is None else float(now_s)
        if self._t0 is None:
            self._t0 = now
        self._rx.prune()
        if self._ns_due is not None and now < self._ns_due:
            self._service_link()
            return False
        # keep a 1 s cadence; re-anchor after a long gap instead of bursting
        if self._ns_due is None or now - self._ns_due >= 1.0:
            self._ns_due = now + 1.0
        else:
            self._ns_due += 1.0
        frames = encode_node_status_frames(
            int(now - self._t0),
            self.node_id,
            self.node_status_priority,
            self._tid_ns,
            health=self.health,
            mode=self.mode,
            vendor_status=self.vendor_status,
        )
        self._tid_ns = (self._tid_ns + 1) % 32
        return self._send_frames(frames)

    def poll(self, now_s: Optional[float] = None) -> int:
        """Non-blocking: read all pending frames, decode ESC Status. Returns frames read."""
        if not self._service_link():
            return 0
        now = self._clock() if now_s is None else float(now_s)
        n = 0
        failed = False
        bus = self._bus
        # Serial-line buses (python-can slcan): recv(0) blocks for the port's
        # read timeout (1 ms by default) when nothing is there, and consumes
        # only what one read returns (a single byte through pyserial's
        # socket:// handler), returning None for a partial line or a non-frame
        # line such as a transmit ack. So for them: only call recv while input
        # is pending, and keep calling it (within a time budget) while it is.
        serial_line = getattr(bus, "serialPortOrig", None) is not None
        deadline = time.perf_counter() + self.max_poll_s
        for _ in range(self.max_poll_iterations):
            if n >= self.max_frames_per_poll:
                break
            if time.perf_counter() > deadline:
                break
            if serial_line and not _rx_pending(bus):
                break
            try:
                msg = bus.recv(timeout=0)
            except Exception as exc:  # can.CanError, OSError, serial errors
                self._on_bus_error(exc, "recv")
                failed = True
                break
            if msg is None:
                if serial_line:
                    continue
                break
            n += 1
            t = self._rx.feed(msg)
            if t is not None:
                self._handle_transfer(t, now)
        if not failed and not self.link_ok:
            self.link_ok = True
            self.link_reason = ""
        return n

    def _handle_transfer(self, t, now: float) -> None:
        if t.data_type_id != ESC_STATUS_DTID:
            return
        p = t.payload
        esc = int(p.esc_index)
        if self.esc_indices is None or esc not in self._esc_to_thruster:
            self.status_unknown_esc += 1
            return
        self.status_rx += 1
        self._status[self._esc_to_thruster[esc]] = {
            "rpm": int(p.rpm),
            "current": float(p.current),
            "voltage": float(p.voltage),
            "temperature": float(p.temperature),
            "error_count": int(p.error_count),
            "power_rating_pct": int(p.power_rating_pct),
            "source_node_id": int(t.source_node_id),
            "t_rx": now,
        }

    def status_report(self, now_s: Optional[float] = None, timeout_s: float = 0.5) -> list[dict]:
        """Per-thruster latest ESC status with a ``flag``.

        ``flag``: "missing" (never heard of), "stale" (nothing within
        ``timeout_s``), "error" (error_count rose since the previous report),
        else "ok". Temperature is in kelvin as on the bus.
        """
        now = self._clock() if now_s is None else float(now_s)
        out = []
        for i in range(self.n_thrusters):
            e = self.esc_indices[i]
            st = self._status.get(i)
            rec: dict = {"thruster": i, "esc_index": e}
            if st is None:
                rec.update({k: None for k in _STATUS_FIELDS})
                rec.update(source_node_id=None, age_s=None, error_count_delta=0, flag="missing")
                out.append(rec)
                continue
            rec.update({k: st[k] for k in _STATUS_FIELDS})
            rec["source_node_id"] = st["source_node_id"]
            age = now - st["t_rx"]
            rec["age_s"] = age
            prev = self._reported_err.get(i)
            delta = 0 if prev is None else st["error_count"] - prev
            self._reported_err[i] = st["error_count"]
            rec["error_count_delta"] = max(delta, 0)
            if age > timeout_s:
                rec["flag"] = "stale"
            elif delta > 0:
                rec["flag"] = "error"
            else:
                rec["flag"] = "ok"
            out.append(rec)
        return out

    def counters(self) -> dict:
        rx = self._rx
        return {
            "frames_sent": self.frames_sent,
            "transfers_sent": self.transfers_sent,
            "send_failures": self.send_failures,
            "frames_rx": rx.frames_rx,
            "garbage_rx": rx.garbage_rx,
            "other_rx": rx.other_rx,
            "error_frames_rx": rx.error_frames_rx,
            "transfer_errors": rx.transfer_errors,
            "status_rx": self.status_rx,
            "status_unknown_esc": self.status_unknown_esc,
            "bus_errors": self.bus_errors,
            "reopen_attempts": self.reopen_attempts,
            "reopens": self.reopens,
        }

    def close(self) -> None:
        """Shut the bus down (only if we opened it); idempotent."""
        with self._reopen_lock:
            self._closed = True
            result, self._reopen_result = self._reopen_result, None
        if result is not None and result[0] is not None:
            _shutdown_bus(result[0])
        th = self._reopen_thread
        if th is not None:
            th.join(timeout=2.0)
        if self._owns_bus:
            self._drop_bus()
        else:
            self._bus = None
        self.link_ok = False
        self.link_reason = "closed"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _ReadAheadPort:
    """Wraps the pyserial port of a python-can ``slcan`` bus so that its byte-by-byte reads come from memory.

    python-can's slcan reader calls ``port.read(1)`` once per received byte, and through pyserial each call
    is a ``select`` plus a ``recv`` (``socket://``) or a ``read`` (a tty): a 27-byte frame line costs
    ~50 system calls, and even the adapter's 2-byte transmit acks (``Z\\r``, three per 8-thruster
    RawCommand) cost ~0.1 ms per tick. This wrapper fetches everything pending in one call (``recv`` with
    MSG_DONTWAIT on the socket, ``read(in_waiting)`` on a tty) and serves ``read``/``in_waiting`` from
    that buffer; when the buffer is empty, ``read`` falls through to the port with its own timeout, so
    python-can's blocking semantics are unchanged. Everything else (write, flush, timeouts, close)
    passes through to the real port.
    """

    __slots__ = ("_port", "_buf")

    def __init__(self, port):
        object.__setattr__(self, "_port", port)
        object.__setattr__(self, "_buf", bytearray())

    def __getattr__(self, name):
        return getattr(self._port, name)

    def __setattr__(self, name, value):
        setattr(self._port, name, value)

    def _fill(self) -> None:
        port = self._port
        sock = getattr(port, "_socket", None)
        if sock is not None:                     # pyserial socket:// (the SITL's adapter emulation, ser2net)
            import socket as _socket  # noqa: PLC0415

            try:
                data = sock.recv(65536, _socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                import serial  # noqa: PLC0415

                raise serial.SerialException(f"read failed: {exc}") from None
            if not data:
                import serial  # noqa: PLC0415

                raise serial.SerialException("socket disconnected")
        else:
            n = port.in_waiting
            if not n:
                return
            data = port.read(n)
        self._buf.extend(data)

    @property
    def in_waiting(self) -> int:
        if not self._buf:
            self._fill()
        return len(self._buf)

    def read(self, size: int = 1) -> bytes:
        buf = self._buf
        if not buf:
            self._fill()
            if not buf:
                return self._port.read(size)
        out = bytes(buf[:size])
        del buf[:size]
        return out

    def reset_input_buffer(self) -> None:
        self._buf.clear()
        self._port.reset_input_buffer()


def _read_ahead(bus):
    """Install `_ReadAheadPort` on a python-can serial-line (slcan) bus; other buses are returned as they are."""
    port = getattr(bus, "serialPortOrig", None)
    if port is not None and not isinstance(port, _ReadAheadPort):
        try:
            bus.serialPortOrig = _ReadAheadPort(port)
        except Exception:  # an unexpected bus class: keep python-can's own reader
            pass
    return bus


def _slcan_write(port, frames: list, timeout: Optional[float]) -> None:
    """All frames of one transfer to a python-can slcan bus's port in one write.

    The same ASCII lines python-can's ``slcanBus.send`` writes for classic data frames (``Tiiiiiiiildd..``
    / ``tiiildd..`` + CR), but one ``write`` + ``flush`` instead of one per frame: a multi-frame
    RawCommand costs one system call, and its frames reach the adapter together.
    """
    if timeout != port.write_timeout:
        port.write_timeout = timeout
    parts = []
    for m in frames:
        if m.is_remote_frame or m.is_fd:
            raise ValueError("_slcan_write: classic data frames only")
        data = bytes(m.data)
        if m.is_extended_id:
            parts.append(b"T%08X%d%s\r" % (m.arbitration_id, len(data), data.hex().upper().encode()))
        else:
            parts.append(b"t%03X%d%s\r" % (m.arbitration_id, len(data), data.hex().upper().encode()))
    port.write(b"".join(parts))
    port.flush()


def _rx_pending(bus) -> bool:
    """True if a serial-line bus (python-can slcan) has unread input bytes."""
    port = getattr(bus, "serialPortOrig", None)
    if port is None:
        return False
    try:
        q = getattr(bus, "_queue", None)
        return bool(port.in_waiting) or bool(q is not None and q.qsize())
    except Exception:
        return True  # let recv() raise and report the real error


def _shutdown_bus(bus) -> None:
    """Shut a bus down, ignoring errors, leaking no file descriptor."""
    port = getattr(bus, "serialPortOrig", None)
    try:
        bus.shutdown()
    except Exception:
        pass
    if port is None:
        return
    # python-can's slcan shutdown() writes "C" before closing the port and
    # skips the close when that write fails (peer gone); and pyserial's
    # socket:// close() skips closing its socket when shutdown() of a dead
    # connection raises. Close both ourselves.
    sock = getattr(port, "_socket", None)
    if sock is not None:
        try:
            sock.close()
        except Exception:
            pass
    try:
        port.close()
    except Exception:
        pass


# --------------------------------------------------------------------------
# Daemon configuration: the ``[can]`` table
# --------------------------------------------------------------------------

#: the daemon's poll() budget per call (one call per loop iteration, after the tick's commands went out):
#: a burst of queued esc.Status frames is spread over several periods instead of delaying the next tick
POLL_BUDGET_S = 0.003

#: python-can ``can.Bus`` arguments that may be given directly in ``[can]``
BUS_KEYS = ("interface", "channel", "bitrate", "sleep_after_open", "tty_baudrate")


@dataclass(frozen=True)
class CanSettings:
    """The validated ``[can]`` table of the daemon configuration (docs/daemon.md)."""

    bus_kwargs: dict = field(default_factory=dict)   # handed to can.Bus(**bus_kwargs)
    node_id: int = 10
    priority: int = PRIORITY_HIGH
    esc_indices: tuple = ()
    status_timeout_s: float = 0.5
    error_hold_s: float = 2.0
    failsafe_on_link_loss: bool = False
    reopen_interval_s: float = 1.0


CAN_KEYS = BUS_KEYS + ("bus_options", "node_id", "priority", "esc_indices", "status_timeout_s", "error_hold_s",
                       "failsafe_on_link_loss", "reopen_interval_s")


def _config_error(msg: str):
    from vehicle.params import ConfigError  # noqa: PLC0415  (daemon-side only)

    return ConfigError(msg)


def _int_key(table: dict, key: str, default: int, lo: int, hi: int) -> int:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _config_error(f"can.{key}: expected an integer, got {v!r}")
    if not lo <= v <= hi:
        raise _config_error(f"can.{key}: must be in {lo}..{hi}, got {v}")
    return int(v)


def _float_key(table: dict, key: str, default: float, lo: float, strict: bool = False) -> float:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _config_error(f"can.{key}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v < lo or (strict and v == lo):
        raise _config_error(f"can.{key}: must be a finite number {'>' if strict else '>='} {lo:g}, got {v!r}")
    return v


def parse_can_table(table: dict, n_thrusters: int) -> CanSettings:
    """Validate the raw ``[can]`` table; raises ``ConfigError`` naming ``can.<key>``.

    Imports python-can (~0.1 s, for the list of interface names) but not
    dronecan, and opens nothing: ``rtd --check`` uses it.
    """
    if not isinstance(table, dict):
        raise _config_error("can: expected a table")
    for k in table:
        if k not in CAN_KEYS:
            raise _config_error(f"can.{k}: unknown key (known: {', '.join(CAN_KEYS)})")
    interface = table.get("interface", "socketcan")
    if not isinstance(interface, str) or not interface:
        raise _config_error(f"can.interface: expected a python-can interface name, got {interface!r}")
    try:
        valid = sorted(_can().VALID_INTERFACES)
    except ImportError as exc:
        raise _config_error(f"can.interface: python-can is not installed ({exc})") from None
    if interface not in valid:
        raise _config_error(f"can.interface: unknown python-can interface {interface!r} "
                            f"(e.g. socketcan, slcan, virtual; all: {', '.join(valid)})")
    if "channel" not in table:
        raise _config_error('can.channel: missing (e.g. "can0", "vcan0", "/dev/ttyACM0", "socket://127.0.0.1:PORT")')
    channel = table["channel"]
    if not isinstance(channel, str) or not channel.strip():
        raise _config_error(f"can.channel: expected a non-empty string, got {channel!r}")
    bus_kwargs: dict = {"interface": interface, "channel": channel}
    if "bitrate" in table:
        bus_kwargs["bitrate"] = _int_key(table, "bitrate", 1000000, 10000, 8000000)
    for key in ("sleep_after_open", "tty_baudrate"):
        if key in table:
            if interface != "slcan":
                raise _config_error(f'can.{key}: only for interface = "slcan"')
            bus_kwargs[key] = (_float_key(table, key, 0.0, 0.0) if key == "sleep_after_open"
                               else _int_key(table, key, 115200, 1, 100000000))
    opts = table.get("bus_options", {})
    if not isinstance(opts, dict):
        raise _config_error("can.bus_options: expected a table of extra can.Bus arguments")
    for k, v in opts.items():
        if k in bus_kwargs or k in BUS_KEYS:
            raise _config_error(f"can.bus_options.{k}: give it as can.{k}")
        bus_kwargs[k] = v
    node_id = _int_key(table, "node_id", 10, 1, 127)
    priority = _int_key(table, "priority", PRIORITY_HIGH, 0, 31)
    esc = table.get("esc_indices", list(range(n_thrusters)))
    if not isinstance(esc, list) or any(isinstance(e, bool) or not isinstance(e, int) for e in esc):
        raise _config_error(f"can.esc_indices: expected a list of integers, got {esc!r}")
    if len(esc) != n_thrusters:
        raise _config_error(f"can.esc_indices: need one ESC index per thruster ({n_thrusters}), got {len(esc)}")
    try:
        esc = _check_esc_indices(esc)
    except ValueError as exc:
        raise _config_error(f"can.esc_indices: {exc}") from None
    fs = table.get("failsafe_on_link_loss", False)
    if not isinstance(fs, bool):
        raise _config_error(f"can.failsafe_on_link_loss: expected true or false, got {fs!r}")
    return CanSettings(
        bus_kwargs=bus_kwargs,
        node_id=node_id,
        priority=priority,
        esc_indices=tuple(esc),
        status_timeout_s=_float_key(table, "status_timeout_s", 0.5, 0.0, strict=True),
        error_hold_s=_float_key(table, "error_hold_s", 2.0, 0.0),
        failsafe_on_link_loss=fs,
        reopen_interval_s=_float_key(table, "reopen_interval_s", 1.0, 0.0, strict=True),
    )


def make_output(table: "dict | CanSettings", n_thrusters: int) -> DroneCanOutput:
    """The daemon's CAN output from its ``[can]`` table (``daemon.outputs`` wraps it).

    Validates the table (``ConfigError`` naming ``can.<key>``) and opens the
    bus. A bus that cannot be opened now is no configuration error: the
    output starts with ``link_ok = False`` and keeps trying to reopen it every
    ``reopen_interval_s`` (the daemon reports the link as down). The settings
    are on the returned object as ``.settings``.
    """
    # a CanSettings is the already validated table (daemon.config parses [can] once)
    settings = table if isinstance(table, CanSettings) else parse_can_table(table, n_thrusters)
    out = DroneCanOutput(
        settings.bus_kwargs,
        node_id=settings.node_id,
        priority=settings.priority,
        esc_indices=list(settings.esc_indices),
        reopen_interval_s=settings.reopen_interval_s,
        max_frames_per_poll=200,
        max_poll_s=POLL_BUDGET_S,
    )
    out.settings = settings
    return out
