"""The daemon's ESC output device on DroneCAN: RawCommand out, NodeStatus at 1 Hz, esc.Status in, link state.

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
    MODE_OPERATIONAL,
    PRIORITY_HIGH,
    PRIORITY_LOW,
    RawCommandEncoder,
    ReceiverCounters,
    TransferReceiver,
    check_esc_indices,
    check_node_id,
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
        Priority of the 1 Hz NodeStatus broadcast.
    reopen_interval_s, background_reopen, send_timeout_s:
        See `wire.dronecan.bus.CanBus`.
    max_frames_per_poll, max_poll_s:
        Bounds of one ``poll()`` call (frames decoded, wall time spent reading pending input); what is left is
        read by the next call.
    clock:
        Monotonic clock used when ``now_s`` is not passed and for reopen pacing (default ``time.monotonic``).
        ``now_s`` given to ``poll`` / ``tick`` / ``status_report`` must be on the same clock.

    Never raises on bus trouble: failures are counted (``bus_errors``), ``link_ok`` goes False with
    ``link_reason`` and, with ``bus_kwargs``, the bus is reopened at most every ``reopen_interval_s``.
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

        self.frames_sent = 0
        self.transfers_sent = 0
        self.send_failures = 0
        self.status_rx = 0
        self.status_unknown_esc = 0
        self._status: dict[int, _Received] = {}  # thruster -> latest decoded status
        self._reported_err: dict[int, int] = {}

        self.settings: Optional[CanSettings] = None  # when built by make_output()
        self.bus = CanBus(bus_kwargs, bus=bus, reopen_interval_s=reopen_interval_s,
                          background_reopen=background_reopen, send_timeout_s=send_timeout_s, clock=clock)

    # ------------------------------------------------------------ config
    def _set_esc_indices(self, esc_indices: Iterable[int]) -> None:
        self.esc_indices = check_esc_indices(list(esc_indices))
        self._esc_to_thruster = {e: i for i, e in enumerate(self.esc_indices)}
        self._encoder = RawCommandEncoder(self.node_id, self.priority, self.esc_indices)

    @property
    def n_thrusters(self) -> int:
        return 0 if self.esc_indices is None else len(self.esc_indices)

    # ------------------------------------------------------------ link state (the bus's)
    @property
    def link_ok(self) -> bool:
        return self.bus.link_ok

    @property
    def link_reason(self) -> str:
        return self.bus.link_reason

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
        """Housekeeping from the daemon loop: 1 Hz NodeStatus, link reopen, stale partial transfers.
        Returns True if a NodeStatus was sent."""
        now = self.clock() if now_s is None else float(now_s)
        if self._t0 is None:
            self._t0 = now
        self._rx.prune()
        if self._ns_due is not None and now < self._ns_due:
            self.bus.ready()
            return False
        # keep a 1 s cadence; re-anchor after a long gap instead of bursting
        if self._ns_due is None or now - self._ns_due >= 1.0:
            self._ns_due = now + 1.0
        else:
            self._ns_due += 1.0
        frames = encode_node_status_frames(int(now - self._t0), self.node_id, self.node_status_priority,
                                           self._tid_ns, health=self.health, mode=self.mode,
                                           vendor_status=self.vendor_status)
        self._tid_ns = (self._tid_ns + 1) % 32
        return self._send_frames(frames)

    def poll(self, now_s: Optional[float] = None) -> int:
        """Non-blocking: read the pending frames (within the poll bounds), decode ESC Status. Returns frames read."""
        now = self.clock() if now_s is None else float(now_s)
        n = 0
        for msg in self.bus.received(self.max_frames_per_poll, self.max_poll_s):
            n += 1
            t = self._rx.feed(msg)
            if t is not None:
                self._handle_transfer(t, now)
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
        reopen_interval_s=settings.reopen_interval_s,
        max_frames_per_poll=200,
        max_poll_s=POLL_BUDGET_S,
    )
    out.settings = settings
    return out
