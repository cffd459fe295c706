"""The daemon's ESC output device on DroneCAN: RawCommand out, NodeStatus + ArmingStatus at 1 Hz, esc.Status in,
link state.

`DroneCanOutput` joins the codec (`wire.dronecan.codec`) to a bus (`wire.dronecan.bus.CanBus`); `daemon.outputs`
wraps it for the control loop, and the SITL bench uses it as the daemon's CAN endpoint. `status_report` gives one
`EscStatus` per thruster. `make_output` builds it from the ``[can]`` table (or from already parsed `CanSettings`).

This module ships to vehicles: it must not import anything from ``sitl``.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Optional, Sequence, Union

import numpy as np

from .bus import CanBus
from .codec import (
    ESC_STATUS_DTID,
    HEALTH_OK,
    MODE_INITIALIZATION,
    PRIORITY_HIGH,
    PRIORITY_LOW,
    RawCommandEncoder,
    ReceiverCounters,
    TransferReceiver,
    check_esc_indices,
    check_node_id,
    encode_arming_status_frames,
    encode_node_status_frames,
    sanitize_commands,
)
from .settings import POLL_BUDGET_S, CanSettings, parse_can_table


class EscState(enum.Enum):
    """State of one thruster's ESC as seen from its esc.Status messages."""

    OK = "ok"            # a fresh status, error count steady
    STALE = "stale"      # heard of, but nothing within the status timeout
    ERROR = "error"      # error count rose since the previous report (or within the hold time, see daemon.outputs)
    MISSING = "missing"  # never heard of

    @property
    def online(self) -> bool:
        """A fresh status was received (OK or ERROR)."""
        return self in (EscState.OK, EscState.ERROR)


@dataclass(frozen=True)
class EscStatus:
    """Latest esc.Status of one thruster's ESC (the values are None while `state` is MISSING).

    Units as on the bus: voltage [V], current [A], temperature [K], rpm (negative in reverse), power rating [%];
    ``age_s`` since reception; ``error_count_delta`` rise of ``error_count`` since the previous report;
    ``error_held``: an error is held for ``can.error_hold_s`` (set by the daemon's adapter)."""

    thruster: int
    esc_index: int
    state: EscState
    error_count: Optional[int] = None
    voltage: Optional[float] = None
    current: Optional[float] = None
    temperature: Optional[float] = None
    rpm: Optional[int] = None
    power_rating_pct: Optional[int] = None
    source_node_id: Optional[int] = None
    age_s: Optional[float] = None
    error_count_delta: int = 0
    error_held: bool = False


@dataclass(frozen=True)
class _Received:
    rpm: int
    current: float
    voltage: float
    temperature: float
    error_count: int
    power_rating_pct: int
    source_node_id: int
    t_rx: float


class DroneCanOutput(ReceiverCounters):
    """Thruster command output + ESC telemetry over a DroneCAN bus.

    Parameters
    ----------
    bus_kwargs:
        ``can.Bus(**bus_kwargs)`` arguments, e.g.
        ``{"interface": "slcan", "channel": "socket://127.0.0.1:PORT", "bitrate": 1000000, "sleep_after_open": 0}``
        or ``{"interface": "socketcan", "channel": "can0"}``. Required unless ``bus`` is given; also used to
        reopen the bus.
    node_id:
        Our DroneCAN node id (1..127).
    priority:
        DroneCAN transfer priority of RawCommand (0 highest .. 31 lowest).
    esc_indices:
        ESC index (position in the RawCommand ``cmd`` array and the ``esc_index`` of Status messages) of each
        thruster. Default 0..n-1 with n = ``n_thrusters`` or the length of the first command vector.
    n_thrusters:
        Number of thrusters when ``esc_indices`` is not given.
    bus:
        An already-open python-can bus (tests). It is never reopened; the link comes back to ``link_ok`` on the
        next successful operation.
    node_status_priority:
        Priority of the 1 Hz NodeStatus (and ArmingStatus) broadcast.
    silence_timeout_s:
        Once an esc.Status has been received on the bus now open, the link is down (``link_reason`` "no ESC
        status ...") when none has come for this long and no input is pending; it is up again with the next one.
        None (default): not judged (ESCs that send no Status). `make_output` passes ``can.silence_timeout_s``
        (default: ``can.status_timeout_s``; 0: not judged).
    reopen_interval_s, background_reopen, send_timeout_s, write_stall_s:
        See `wire.dronecan.bus.CanBus`.
    max_frames_per_poll, max_poll_s:
        Bounds of one ``poll()`` call (frames decoded, wall time spent reading pending input); what is left is
        read by the next call.
    clock:
        Monotonic clock used when ``now_s`` is not passed and for reopen pacing (default ``time.monotonic``).
        ``now_s`` given to ``poll`` / ``tick`` / ``status_report`` must be on the same clock.

    Never raises on bus trouble: failures are counted (``bus_errors``), ``link_ok`` goes False with
    ``link_reason`` and, with ``bus_kwargs``, the bus is reopened at most every ``reopen_interval_s``. Malformed
    input lines (``parse_errors``) and transfers dropped behind a slow serial line (``tx_dropped``) are counted and
    keep the link.

    NodeStatus tells what the owner says with `set_node_state` (health, mode, vendor-specific status code); until
    then it says health OK, mode INITIALIZATION. ArmingStatus is broadcast with it once the owner has told its
    arming state (`set_arming`). A change of either is broadcast at the next `tick`, not a second later.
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
        silence_timeout_s: Optional[float] = None,
        reopen_interval_s: float = 1.0,
        background_reopen: bool = True,
        send_timeout_s: float = 0.01,
        write_stall_s: float = 2.0,
        max_frames_per_poll: int = 1000,
        max_poll_s: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
    ):
        check_node_id(node_id, priority)
        check_node_id(node_id, node_status_priority)
        if bus is None and bus_kwargs is None:
            raise ValueError("need bus_kwargs or an open bus")
        self.node_id = int(node_id)
        self.priority = int(priority)
        self.node_status_priority = int(node_status_priority)
        self.max_frames_per_poll = int(max_frames_per_poll)
        self.max_poll_s = float(max_poll_s)
        self.clock = clock     # the device's clock (now_s arguments are on it); public for the daemon adapter

        self.esc_indices: Optional[list[int]] = None
        if esc_indices is not None:
            self._set_esc_indices(esc_indices)
        elif n_thrusters is not None:
            self._set_esc_indices(range(int(n_thrusters)))

        # NodeStatus / ArmingStatus contents (the owner sets them: set_node_state, set_arming)
        self.health = HEALTH_OK
        self.mode = MODE_INITIALIZATION
        self.vendor_status = 0
        self.armed: Optional[bool] = None          # None: not told, no ArmingStatus
        self._sent_state: Optional[tuple] = None   # (health, mode, vendor_status, armed) last broadcast
        self.silence_timeout_s = None if silence_timeout_s is None else float(silence_timeout_s)
        self._t_status: Optional[float] = None     # last esc.Status on the bus now open
        self._bus_epoch = 0                         # bus.reopens when _t_status was set
        self.silent = False

        self._rx = TransferReceiver(wanted_dtids=(ESC_STATUS_DTID,))
        self._tid_raw = 0
        self._tid_ns = 0
        self._tid_arm = 0
        self._t0: Optional[float] = None
        self._ns_due: Optional[float] = None
        self.last_u: Optional[np.ndarray] = None

        self.frames_sent = 0
        self.transfers_sent = 0
        self.send_failures = 0
        self.status_rx = 0
        self.status_unknown_esc = 0
        self._status: dict[int, _Received] = {}  # thruster -> latest decoded status
        self._reported_err: dict[int, int] = {}

        self.settings: Optional[CanSettings] = None  # when built by make_output()
        self.bus = CanBus(bus_kwargs, bus=bus, reopen_interval_s=reopen_interval_s,
                          background_reopen=background_reopen, send_timeout_s=send_timeout_s,
                          write_stall_s=write_stall_s, clock=clock)

    # ------------------------------------------------------------ config
    def _set_esc_indices(self, esc_indices: Iterable[int]) -> None:
        self.esc_indices = check_esc_indices(list(esc_indices))
        self._esc_to_thruster = {e: i for i, e in enumerate(self.esc_indices)}
        self._encoder = RawCommandEncoder(self.node_id, self.priority, self.esc_indices)

    @property
    def n_thrusters(self) -> int:
        return 0 if self.esc_indices is None else len(self.esc_indices)

    # ------------------------------------------------------------ link state (the bus's, and ESC silence)
    @property
    def link_ok(self) -> bool:
        return self.bus.link_ok and not self.silent

    @property
    def link_reason(self) -> str:
        if not self.bus.link_ok:
            return self.bus.link_reason
        if self.silent:
            return f"no ESC status for {self.silence_timeout_s:g} s"
        return ""

    def _judge_silence(self, now: float) -> None:
        if self.bus.reopens != self._bus_epoch:       # a new connection: heard of nothing on it yet
            self._bus_epoch = self.bus.reopens
            self._t_status = None
        if self.silence_timeout_s is None or self._t_status is None:
            self.silent = False
        elif now - self._t_status <= self.silence_timeout_s:
            self.silent = False
        elif self.bus.rx_idle:                        # input read up and still nothing: the ESCs are silent
            self.silent = True

    @property
    def bus_errors(self) -> int:
        return self.bus.bus_errors

    @property
    def reopen_attempts(self) -> int:
        return self.bus.reopen_attempts

    @property
    def reopens(self) -> int:
        return self.bus.reopens

    @property
    def reopen_interval_s(self) -> float:
        return self.bus.reopen_interval_s

    @reopen_interval_s.setter
    def reopen_interval_s(self, value: float) -> None:
        self.bus.reopen_interval_s = float(value)

    def _send_frames(self, frames: list) -> bool:
        if not self.bus.send(frames):
            self.send_failures += 1
            return False
        self.frames_sent += len(frames)
        self.transfers_sent += 1
        return True

    # ------------------------------------------------------------ public API
    def set_node_state(self, health: int, mode: int, vendor_status: int = 0) -> None:
        """What the next NodeStatus says: ``health`` (HEALTH_OK..HEALTH_CRITICAL), ``mode`` (MODE_OPERATIONAL,
        MODE_INITIALIZATION, MODE_MAINTENANCE, MODE_SOFTWARE_UPDATE, MODE_OFFLINE), the 16-bit vendor-specific
        status code. ValueError outside those ranges. A change goes out at the next `tick`."""
        health, mode, vendor_status = int(health), int(mode), int(vendor_status)
        if not 0 <= health <= 3:
            raise ValueError(f"health must be 0..3, got {health}")
        if mode not in (0, 1, 2, 3, 7):
            raise ValueError(f"mode must be 0, 1, 2, 3 or 7, got {mode}")
        if not 0 <= vendor_status <= 0xFFFF:
            raise ValueError(f"vendor_status must be 0..65535, got {vendor_status}")
        self.health, self.mode, self.vendor_status = health, mode, vendor_status

    def set_arming(self, armed: bool) -> None:
        """What ArmingStatus says (FULLY_ARMED / DISARMED); broadcast from then on. A change goes out at the next
        `tick`."""
        self.armed = bool(armed)

    def send_commands(self, u) -> bool:
        """Broadcast one RawCommand with the normalised thruster commands ``u``.

        Non-finite entries are sent as 0 and values are clipped to [-1, 1]. Returns True if all frames of the
        transfer were handed to the bus. Raises ValueError only if ``len(u)`` does not match the thruster count.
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
        """Housekeeping from the daemon loop: 1 Hz NodeStatus (+ ArmingStatus once told), sent at once when what
        they say changed; link reopen; stale partial transfers. Returns True if a NodeStatus was sent."""
        now = self.clock() if now_s is None else float(now_s)
        if self._t0 is None:
            self._t0 = now
        self._rx.prune()
        state = (self.health, self.mode, self.vendor_status, self.armed)
        if self._ns_due is not None and now < self._ns_due and state == self._sent_state:
            self.bus.ready()
            return False
        # keep a 1 s cadence; re-anchor after a long gap or a change instead of bursting
        if self._ns_due is None or now - self._ns_due >= 1.0 or state != self._sent_state:
            self._ns_due = now + 1.0
        else:
            self._ns_due += 1.0
        self._sent_state = state
        frames = encode_node_status_frames(int(now - self._t0), self.node_id, self.node_status_priority,
                                           self._tid_ns, health=self.health, mode=self.mode,
                                           vendor_status=self.vendor_status)
        self._tid_ns = (self._tid_ns + 1) % 32
        ok = self._send_frames(frames)
        if self.armed is not None:
            self._send_frames(encode_arming_status_frames(self.armed, self.node_id, self.node_status_priority,
                                                          self._tid_arm))
            self._tid_arm = (self._tid_arm + 1) % 32
        return ok

    def poll(self, now_s: Optional[float] = None) -> int:
        """Non-blocking: read the pending frames (within the poll bounds), decode ESC Status. Returns frames read."""
        now = self.clock() if now_s is None else float(now_s)
        n = 0
        for msg in self.bus.received(self.max_frames_per_poll, self.max_poll_s):
            n += 1
            t = self._rx.feed(msg)
            if t is not None:
                self._handle_transfer(t, now)
        self._judge_silence(now)
        return n

    def _handle_transfer(self, t, now: float) -> None:
        if t.data_type_id != ESC_STATUS_DTID:
            return
        p = t.payload
        self._t_status = now
        self._bus_epoch = self.bus.reopens
        esc = int(p.esc_index)
        if self.esc_indices is None or esc not in self._esc_to_thruster:
            self.status_unknown_esc += 1
            return
        self.status_rx += 1
        self._status[self._esc_to_thruster[esc]] = _Received(
            rpm=int(p.rpm), current=float(p.current), voltage=float(p.voltage), temperature=float(p.temperature),
            error_count=int(p.error_count), power_rating_pct=int(p.power_rating_pct),
            source_node_id=int(t.source_node_id), t_rx=now)

    def status_report(self, now_s: Optional[float] = None, timeout_s: float = 0.5) -> list[EscStatus]:
        """Per-thruster latest ESC status.

        ``state``: MISSING (never heard of), STALE (nothing within ``timeout_s``), ERROR (error_count rose since
        the previous report), else OK. Temperature is in kelvin as on the bus.
        """
        now = self.clock() if now_s is None else float(now_s)
        out = []
        for i in range(self.n_thrusters):
            e = self.esc_indices[i]
            st = self._status.get(i)
            if st is None:
                out.append(EscStatus(thruster=i, esc_index=e, state=EscState.MISSING))
                continue
            age = now - st.t_rx
            prev = self._reported_err.get(i)
            delta = max(0 if prev is None else st.error_count - prev, 0)
            self._reported_err[i] = st.error_count
            if age > timeout_s:
                state = EscState.STALE
            elif delta > 0:
                state = EscState.ERROR
            else:
                state = EscState.OK
            out.append(EscStatus(thruster=i, esc_index=e, state=state, error_count=st.error_count,
                                 voltage=st.voltage, current=st.current, temperature=st.temperature, rpm=st.rpm,
                                 power_rating_pct=st.power_rating_pct, source_node_id=st.source_node_id,
                                 age_s=age, error_count_delta=delta))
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
            "parse_errors": self.bus.parse_errors,
            "tx_dropped": self.bus.tx_dropped,
            "write_timeouts": self.bus.write_timeouts,
            "tx_backlog": self.bus.tx_backlog,
        }

    def close(self) -> None:
        """Shut the bus down (only if we opened it); idempotent."""
        self.bus.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_output(table: Union[dict, CanSettings], n_thrusters: int) -> DroneCanOutput:
    """The daemon's CAN output from its ``[can]`` table (``daemon.outputs`` wraps it).

    ``table`` is the raw table (validated here: ``ConfigError`` naming ``can.<key>``) or `CanSettings` already
    parsed for ``n_thrusters``. Opens the bus. A bus that cannot be opened now is no configuration error: the
    output starts with ``link_ok = False`` and keeps trying to reopen it every ``reopen_interval_s`` (the daemon
    reports the link as down). The settings are on the returned object as ``.settings``.
    """
    if isinstance(table, CanSettings):
        settings = table
        if len(settings.esc_indices) != n_thrusters:
            raise ValueError(f"CanSettings carry {len(settings.esc_indices)} ESC indices for {n_thrusters} thrusters")
    else:
        settings = parse_can_table(table, n_thrusters)
    out = DroneCanOutput(
        settings.bus_kwargs,
        node_id=settings.node_id,
        priority=settings.priority,
        esc_indices=list(settings.esc_indices),
        silence_timeout_s=settings.silence_timeout,
        reopen_interval_s=settings.reopen_interval_s,
        max_frames_per_poll=200,
        max_poll_s=POLL_BUDGET_S,
    )
    out.settings = settings
    return out
