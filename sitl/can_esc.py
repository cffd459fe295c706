"""Emulated DroneCAN ESCs for the SITL plant.

:class:`EmulatedEscs` plays a set of ESCs on the CAN bus: it consumes the
frames the daemon transmitted (from :class:`sitl.slcan_server.SlcanServer`,
or from any python-can bus such as socketcan ``vcan0``), reassembles the
DroneCAN transfers with the ``dronecan`` package (via
``wire.dronecan.TransferReceiver``), turns ``uavcan.equipment.esc.RawCommand``
into normalised commands ``u = cmd / 8191`` per thruster and produces
``uavcan.equipment.esc.Status`` frames for each ESC at a configurable rate.

Typical SITL step::

    escs.service(server.recv, server.send, now, thrust=thrust_n)
    u, t_cmd, seq = escs.latest_commands()

Lockstep: the SITL can treat the arrival of a RawCommand transfer as the
daemon's answer to the odometry it just published; see
:meth:`EmulatedEscs.wait_for_command`.
"""

from __future__ import annotations

import time
from typing import Callable, Iterable, Optional, Sequence, Union

import numpy as np

from wire.dronecan import (
    CMD_SCALE,
    NODE_STATUS_DTID,
    PRIORITY_MEDIUM,
    RAW_COMMAND_DTID,
    ReceiverCounters,
    TransferReceiver,
    check_esc_indices,
    check_node_id,
    dronecan_module,
    encode_message_frames,
)

#: (thruster index, u, thrust [N] or None) -> current [A]
CurrentModel = Callable[[int, float, Optional[float]], float]


class EmulatedEscs(ReceiverCounters):
    """``n`` ESCs answering on DroneCAN.

    Parameters
    ----------
    n:
        Number of thrusters / ESCs.
    node_id:
        Node id the Status messages come from: one int for a multi-channel
        ESC board, or one per ESC (separate ESC nodes).
    esc_indices:
        ESC index of each thruster (RawCommand array position, Status
        ``esc_index``); default 0..n-1.
    accept_from:
        If given, RawCommand from node ids outside this set is ignored and
        counted in ``rejected_source``.
    status_rate_hz:
        Status broadcast rate per ESC (0 disables); the ESCs are phase
        staggered so they do not all transmit in the same step.
    voltage, max_rpm, max_current_a, max_thrust_n, idle_current_a:
        Parameters of the simple telemetry model: ``rpm = max_rpm * u``
        (negative in reverse), current ``idle + max_current * |u|**3`` or,
        when the thrust is passed, ``idle + max_current * (|T|/max_thrust)**1.5``
        (propeller power ~ thrust^1.5), unless ``current_model`` is given.
    ambient_k, temp_rise_k_per_a, temp_tau_s:
        First-order winding temperature model (kelvin, as on the bus).
    """

    def __init__(
        self,
        n: int,
        node_id: Union[int, Sequence[int]] = 60,
        esc_indices: Optional[Sequence[int]] = None,
        *,
        accept_from: Optional[Iterable[int]] = None,
        status_rate_hz: float = 20.0,
        priority: int = PRIORITY_MEDIUM,
        voltage: float = 48.0,
        max_rpm: float = 3000.0,
        max_current_a: float = 20.0,
        idle_current_a: float = 0.1,
        max_thrust_n: float = 50.0,
        current_model: Optional[CurrentModel] = None,
        ambient_k: float = 288.15,
        temp_rise_k_per_a: float = 1.5,
        temp_tau_s: float = 60.0,
    ):
        self.n = int(n)
        if esc_indices is None:
            esc_indices = range(self.n)
        self.esc_indices = check_esc_indices(esc_indices)
        if len(self.esc_indices) != self.n:
            raise ValueError("len(esc_indices) != n")
        if isinstance(node_id, (int, np.integer)):
            self.node_ids = [int(node_id)] * self.n
        else:
            self.node_ids = [int(x) for x in node_id]
            if len(self.node_ids) != self.n:
                raise ValueError("need one node id per ESC")
        for nid in self.node_ids:
            check_node_id(nid, priority)
        self.priority = int(priority)
        self.accept_from = None if accept_from is None else frozenset(int(x) for x in accept_from)
        self.status_rate_hz = float(status_rate_hz)
        self.voltage = float(voltage)
        self.max_rpm = float(max_rpm)
        self.max_current_a = float(max_current_a)
        self.idle_current_a = float(idle_current_a)
        self.max_thrust_n = float(max_thrust_n)
        self.current_model = current_model
        self.ambient_k = float(ambient_k)
        self.temp_rise_k_per_a = float(temp_rise_k_per_a)
        self.temp_tau_s = float(temp_tau_s)

        self._dc = dronecan_module()
        self._rx = TransferReceiver(wanted_dtids=(RAW_COMMAND_DTID, NODE_STATUS_DTID))
        self._u = np.zeros(self.n)
        self._t_cmd: Optional[float] = None
        self._seq = 0
        self.last_source_node_id: Optional[int] = None
        self.last_transfer_id: Optional[int] = None
        self.error_count = np.zeros(self.n, dtype=np.int64)
        self.temperature_k = np.full(self.n, self.ambient_k)
        self.current_a = np.zeros(self.n)
        self._t_temp: Optional[float] = None
        self._next_due: Optional[np.ndarray] = None
        # transfer ids are per (source node, data type)
        self._tid: dict[int, int] = {}
        #: latest NodeStatus per source node: {node: (t, uptime, health, mode)}
        self.node_status: dict[int, tuple] = {}

        self.commands_rx = 0
        self.rejected_source = 0
        self.status_sent = 0

    # ----------------------------------------------------------- counters
    def counters(self) -> dict:
        return {
            "frames_rx": self._rx.frames_rx,
            "garbage_rx": self._rx.garbage_rx,
            "other_rx": self._rx.other_rx,
            "transfer_errors": self._rx.transfer_errors,
            "commands_rx": self.commands_rx,
            "rejected_source": self.rejected_source,
            "status_sent": self.status_sent,
        }

    # ----------------------------------------------------------- receive
    def feed(self, msg, now: Optional[float] = None) -> bool:
        """Consume one CAN frame. True if it completed an accepted RawCommand."""
        if msg is None:
            return False
        t = self._rx.feed(msg)
        if t is None:
            return False
        now = time.monotonic() if now is None else float(now)
        src = int(t.source_node_id)
        if t.data_type_id == NODE_STATUS_DTID:
            p = t.payload
            self.node_status[src] = (now, int(p.uptime_sec), int(p.health), int(p.mode))
            return False
        if t.data_type_id != RAW_COMMAND_DTID:
            return False
        if self.accept_from is not None and src not in self.accept_from:
            self.rejected_source += 1
            return False
        cmd = list(t.payload.cmd)
        u = np.zeros(self.n)
        for i, e in enumerate(self.esc_indices):
            if e < len(cmd):
                u[i] = max(-1.0, min(1.0, cmd[e] / CMD_SCALE))
        self._u = u
        self._t_cmd = now
        self._seq += 1
        self.commands_rx += 1
        self.last_source_node_id = src
        self.last_transfer_id = int(t.transfer_id)
        return True

    def latest_commands(self) -> tuple[np.ndarray, Optional[float], int]:
        """(u copy, time of the last accepted RawCommand or None, sequence number)."""
        return self._u.copy(), self._t_cmd, self._seq

    def commands_at(self, now: float, timeout_s: float = 0.5) -> np.ndarray:
        """Commands as an ESC applies them: zeros when the last command is older
        than ``timeout_s`` (ESC command timeout) or none was received."""
        if self._t_cmd is None or now - self._t_cmd > timeout_s:
            return np.zeros(self.n)
        return self._u.copy()

    def inject_error(self, thruster: int, count: int = 1) -> None:
        """Raise the error_count the ESC of ``thruster`` reports."""
        self.error_count[thruster] += int(count)

    # ----------------------------------------------------------- transmit
    def _current(self, i: int, u: float, thrust: Optional[float]) -> float:
        if self.current_model is not None:
            return float(self.current_model(i, u, thrust))
        if thrust is not None and np.isfinite(thrust) and self.max_thrust_n > 0:
            x = min(abs(float(thrust)) / self.max_thrust_n, 1.0)
            return self.idle_current_a + self.max_current_a * x**1.5
        return self.idle_current_a + self.max_current_a * abs(u) ** 3

    def _next_tid(self, node: int) -> int:
        tid = self._tid.get(node, 0)
        self._tid[node] = (tid + 1) % 32
        return tid

    def status_frame_for(self, i: int, now: float, thrust: Optional[float] = None) -> list:
        """Status transfer frames for thruster ``i`` right now (ignores the rate)."""
        u = float(self._u[i])
        cur = self._current(i, u, thrust)
        self.current_a[i] = cur
        msg = self._dc.uavcan.equipment.esc.Status(
            error_count=int(self.error_count[i]) & 0xFFFFFFFF,
            voltage=self.voltage,
            current=cur,
            temperature=float(self.temperature_k[i]),
            rpm=int(round(self.max_rpm * u)),
            power_rating_pct=int(min(127, round(100.0 * cur / max(self.max_current_a, 1e-9)))),
            esc_index=self.esc_indices[i],
        )
        node = self.node_ids[i]
        return encode_message_frames(msg, node, self.priority, self._next_tid(node))

    def status_frames(self, now: float, thrust=None) -> list:
        """Status frames of every ESC whose broadcast is due at ``now``.

        ``thrust``: optional per-thruster thrust [N] from the plant for the
        current model. Also advances the temperature model.
        """
        now = float(now)
        th = None if thrust is None else np.asarray(thrust, dtype=float).reshape(-1)
        self._advance_temperature(now)
        if self.status_rate_hz <= 0:
            return []
        period = 1.0 / self.status_rate_hz
        if self._next_due is None:
            self._next_due = now + period * np.arange(self.n) / max(self.n, 1)
        out = []
        for i in range(self.n):
            if now + 1e-9 < self._next_due[i]:
                continue
            self._next_due[i] += period
            if self._next_due[i] <= now:  # long gap: re-anchor instead of bursting
                self._next_due[i] = now + period
            out.extend(self.status_frame_for(i, now, None if th is None else float(th[i])))
            self.status_sent += 1
        return out

    def _advance_temperature(self, now: float) -> None:
        if self._t_temp is None:
            self._t_temp = now
            return
        dt = max(0.0, now - self._t_temp)
        self._t_temp = now
        if dt == 0.0 or self.temp_tau_s <= 0:
            return
        target = self.ambient_k + self.temp_rise_k_per_a * self.current_a
        a = 1.0 - np.exp(-dt / self.temp_tau_s)
        self.temperature_k += a * (target - self.temperature_k)

    # ----------------------------------------------------------- glue
    def service(
        self,
        recv: Callable[[float], object],
        send: Optional[Callable[[object], object]],
        now: float,
        thrust=None,
        max_frames: int = 1000,
    ) -> int:
        """One SITL step: drain ``recv(0)`` (bounded), then send due Status frames.

        ``recv``/``send`` are e.g. ``SlcanServer.recv``/``.send`` or a python-can
        bus's ``recv``/``send``. Returns the number of frames consumed.
        """
        n = 0
        while n < max_frames:
            msg = recv(0)
            if msg is None:
                break
            n += 1
            self.feed(msg, now)
        if send is not None:
            for m in self.status_frames(now, thrust):
                send(m)
        return n

    def wait_for_command(
        self,
        recv: Callable[[float], object],
        after_seq: int,
        timeout_s: float,
        clock: Callable[[], float] = time.monotonic,
        max_frames: int = 10000,
    ) -> bool:
        """Block (bounded by ``timeout_s`` and ``max_frames``) until a RawCommand
        with sequence number > ``after_seq`` has been accepted.

        Lockstep over CAN: the SITL publishes odometry, remembers ``seq`` from
        :meth:`latest_commands`, and calls this to wait for the daemon's
        answer before integrating the next step.
        """
        deadline = clock() + timeout_s
        for _ in range(max_frames):
            if self._seq > after_seq:
                return True
            left = deadline - clock()
            if left <= 0:
                break
            msg = recv(left)
            if msg is not None:
                self.feed(msg, clock())
        return self._seq > after_seq
