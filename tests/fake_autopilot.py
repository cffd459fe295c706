"""A small fake ArduSub for the tests: the MAVLink surface rtd needs, as ArduSub 4.7 speaks it (measured),
on a real UDP socket on 127.0.0.1 (udpin, port 0), run in a thread for a bounded time.

* HEARTBEAT type 12 (SUBMARINE), autopilot 3 (ARDUPILOTMEGA), base_mode SAFETY_ARMED when `armed`;
  AHRS2 (an ArduPilot-only message) now and then.
* No stream by default; MAV_CMD_SET_MESSAGE_INTERVAL for 31 / 32 -> ACCEPTED and streamed at the asked
  interval (capped at 200 Hz), both with the same time_boot_ms; 331 -> DENIED. LOCAL_POSITION_NED only
  once `origin` is set.
* PARAM_REQUEST_READ by name -> PARAM_VALUE (unknown names: no answer), PARAM_SET -> set + PARAM_VALUE.
* RC_CHANNELS_OVERRIDE accepted only from system `params["MAV_GCS_SYSID"]`, applied only to channels whose
  output has SERVOn_FUNCTION = RCINn; ignore/release values as in GCS_MAVLINK::handle_rc_channels_override.
  `servo` is the PWM on outputs 1..8 (0 = no pulse), `overrides` every accepted message, `rejected_sysid`
  the count of overrides from another system.
"""
from __future__ import annotations

import math
import threading
import time

from wire.mavlink import Link, dialect_module

A = dialect_module("ardupilotmega")
UINT16_MAX = 65535


class FakeArduSub:
    def __init__(self, sysid: int = 1, armed: bool = False, origin: bool = True, params: dict | None = None,
                 pose=None):
        self.link = Link("udpin:127.0.0.1:0", "fake-ardusub", sysid, 1, dialect="ardupilotmega")
        self.port = int(self.link.local_address.rsplit(":", 1)[1])
        self.sysid = sysid
        self.armed = armed
        self.origin = origin
        self.params = {f"SERVO{i}_FUNCTION": 32.0 + i for i in range(1, 9)}      # motor 1..8
        self.params.update({"MAV_GCS_SYSID": 255.0, "RC_OVERRIDE_TIME": 3.0, "MAV_SYSID": float(sysid)})
        if params:
            self.params.update(params)
        # pose: callable(t) -> (x, y, z, roll, pitch, yaw, vx_ned, vy_ned, vz_ned)
        self.pose = pose or (lambda t: (0.0, 0.0, 1.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))
        self.intervals: dict[int, float] = {}
        self.rc: list[int] = [0] * 18             # override value per RC channel (0 = none)
        self.rc_time = [-math.inf] * 18
        self.overrides: list[tuple[float, int, list[int]]] = []   # (t, srcSystem, chan1..18) accepted
        self.rejected_sysid = 0
        self.param_sets: list[tuple[str, float]] = []
        self.acks: list[tuple[int, int]] = []
        self.t0 = time.monotonic()
        self._next = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    # ---- the autopilot's outputs --------------------------------------------------------------------
    def servo(self, output: int) -> int:
        """PWM on SERVO`output` now: the RC override of its passthrough channel (lapses after
        RC_OVERRIDE_TIME), 0 when nothing drives it; a motor function gives 1500 (ArduSub's own mixer)."""
        f = int(self.params.get(f"SERVO{output}_FUNCTION", 0))
        if 51 <= f <= 66:
            ch = f - 50
            if time.monotonic() - self.rc_time[ch - 1] <= self.params["RC_OVERRIDE_TIME"]:
                return self.rc[ch - 1]
            return 0
        return 1500 if 33 <= f <= 40 else 0

    # ---- thread -------------------------------------------------------------------------------------
    def start(self, max_s: float = 60.0) -> "FakeArduSub":
        self._thread = threading.Thread(target=self._run, args=(max_s,), daemon=True)
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self.link.close()

    def _due(self, key, period: float, now: float) -> bool:
        if now >= self._next.get(key, 0.0):
            self._next[key] = max(self._next.get(key, now) + period, now)
            return True
        return False

    def _run(self, max_s: float):
        import select
        end = time.monotonic() + max_s
        while not self._stop.is_set() and time.monotonic() < end:
            try:
                r, _, _ = select.select([self.link], [], [], 0.002)
            except (OSError, ValueError):
                return
            if r:
                for m in self.link.read():
                    with self._lock:
                        self._handle(m)
            now = time.monotonic()
            tb = int((now - self.t0) * 1000)
            if self._due("hb", 0.2, now):
                base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (A.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.link.send(A.MAVLink_heartbeat_message(A.MAV_TYPE_SUBMARINE, A.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                           base, 19, A.MAV_STATE_ACTIVE, 3))
                self.link.send(A.MAVLink_ahrs2_message(0.0, 0.0, 0.3, 0.0, 0, 0))
            x, y, z, ph, th, ps, vx, vy, vz = self.pose(now - self.t0)
            if 31 in self.intervals and self._due(31, self.intervals[31], now):
                from vehicle.kinematics import euler_to_quaternion
                q = euler_to_quaternion(ph, th, ps)
                self.link.send(A.MAVLink_attitude_quaternion_message(tb, *q, 0.0, 0.0, 0.0))
                if 32 in self.intervals and self.origin:
                    self.link.send(A.MAVLink_local_position_ned_message(tb, x, y, z, vx, vy, vz))

    def _handle(self, m):
        mid = m.get_msgId()
        src = m.get_srcSystem()
        if mid == A.MAVLINK_MSG_ID_COMMAND_LONG and m.command == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, us = int(m.param1), m.param2
            if msg_id in (31, 32, 30, 36):
                self.intervals[msg_id] = max(us * 1e-6, 1.0 / 200.0)
                res = A.MAV_RESULT_ACCEPTED
            else:
                res = A.MAV_RESULT_DENIED
            self.acks.append((msg_id, res))
            self.link.send(A.MAVLink_command_ack_message(m.command, res, 0, 0, src, m.get_srcComponent()))
        elif mid == A.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.rstrip("\x00")
            if name in self.params:
                self._param_value(name)
        elif mid == A.MAVLINK_MSG_ID_PARAM_SET:
            name = (m.param_id if isinstance(m.param_id, str) else m.param_id.decode()).rstrip("\x00")
            if name in self.params:
                self.params[name] = float(m.param_value)
                self.param_sets.append((name, float(m.param_value)))
                self._param_value(name)
        elif mid == A.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE:
            if src != int(self.params["MAV_GCS_SYSID"]):
                self.rejected_sysid += 1
                return
            vals = [getattr(m, f"chan{i}_raw") for i in range(1, 19)]
            now = time.monotonic()
            for i, v in enumerate(vals):
                if i < 8:
                    if v == UINT16_MAX:
                        continue
                elif v in (0, UINT16_MAX):
                    continue
                elif v == UINT16_MAX - 1:
                    v = 0
                self.rc[i] = v
                self.rc_time[i] = now if v else -math.inf
            self.overrides.append((now, src, vals))

    def _param_value(self, name: str):
        names = sorted(self.params)
        self.link.send(A.MAVLink_param_value_message(name.encode(), self.params[name], A.MAV_PARAM_TYPE_REAL32,
                                                     len(names), names.index(name)))
