"""`rt-sitl serve --autopilot ardusub`: ArduSub's MAVLink surface in front of the plant.

The emulation is an endpoint of the one SITL step loop (`sitl.serve.SitlServer`): it replaces the plant's
own ODOMETRY stream and HIL_ACTUATOR_CONTROLS input with what an ArduSub autopilot (4.7-dev, frame
vectored_6dof) offers a companion computer, and it is the loop's command source (`sitl.sources` protocol):
the plant is driven by the servo outputs SERVO1..n (PWM) through the vehicle file's [thrusters.pwm]
curve, as ArduSub's own SITL (libraries/SITL/SIM_Submarine.cpp) drives thruster i from servo i.

What it does, each behaviour with its source (M = measured on ArduSub SITL, see docs/sitl-ardusub.md;
S = ArduPilot source file):

* HEARTBEAT type 12 SUBMARINE, autopilot 3 ARDUPILOTMEGA, custom_mode 19 MANUAL (M), base_mode
  CUSTOM_MODE | STABILIZE | MANUAL_INPUT, + SAFETY_ARMED when armed (S: ArduSub/GCS_MAVLink_Sub.cpp);
  armed by MAV_CMD_COMPONENT_ARM_DISARM.
* Streams only as requested: MAV_CMD_SET_MESSAGE_INTERVAL for ATTITUDE (30), ATTITUDE_QUATERNION (31,
  body rates), LOCAL_POSITION_NED (32, NED velocity), SERVO_OUTPUT_RAW (36) and the default-stream
  messages -> ACCEPTED; intervals below 5000 us are capped at 200 Hz with the STATUSTEXT "Requested rate
  for message ID n too fast. Increase SCHED_LOOP_RATE" (M); ODOMETRY (331) and any id ArduSub has no
  ap_message for -> DENIED with "No ap_message for mavlink id (n)" (M); MAV_CMD_REQUEST_MESSAGE for such
  an id FAILED (M). Unrequested: ATTITUDE, AHRS2 and SIMSTATE at 10 Hz, SERVO_OUTPUT_RAW at 2 Hz (M,
  a subset of the default streams).
* LOCAL_POSITION_NED exists only once the EKF has an origin: `origin_delay_s` of simulated time after
  the first step (M: 19-30 s on ArduSub SITL; shorter by default here), announced "EKF3 IMU0 origin set".
* Parameters over the parameter protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE):
  MAV_SYSID, MAV_GCS_SYSID (255), RC_OVERRIDE_TIME (3), FRAME_CONFIG (2), SERVO1..16_FUNCTION (33..40 for
  the motors, or 59..66 = RCIN9..16 with `passthrough`), ... (M: names and defaults of this firmware).
  SERVOn_FUNCTION, MAV_GCS_SYSID and RC_OVERRIDE_TIME act at once; MAV_SYSID would need a reboot.
* RC_CHANNELS_OVERRIDE (S: libraries/GCS_MAVLink/GCS_Common.cpp handle_rc_channels_override,
  libraries/RC_Channel/RC_Channel.cpp): only from sysid == MAV_GCS_SYSID (others refused, counted);
  channels 1-8: UINT16_MAX = ignore the field, 0 = release; channels 9-18: 0 and UINT16_MAX = ignore,
  UINT16_MAX-1 = release; each channel's override lapses RC_OVERRIDE_TIME s after it was last set
  (0 = overrides disabled, < 0 = never lapse). An output whose SERVOn_FUNCTION is RCINk (51..66) follows RC
  channel k: the override in force, else the RC input, which with no receiver is 0 (no pulse, no thrust)
  (M). Passthrough outputs drive the thrusters armed or not (M). Override values on channels no output
  passes through are counted `override_fields_ignored`.
* Motor outputs (SERVOn_FUNCTION 33..40) stay at 1500 us armed or not: ArduSub's own mixer (pilot input,
  MANUAL_CONTROL) is not emulated (M: no pilot input -> 1500).
* HIL_ACTUATOR_CONTROLS: no handler, no ACK, no effect (M), counted. MAV_CMD_DO_SET_ACTUATOR: UNSUPPORTED
  (M). MAV_CMD_DO_SET_SERVO on a motor channel: FAILED + "ServoRelayEvent: Channel n is already in use"
  (M); on a channel with function 0 it sets that output (M: accepted).
* `arm_after_s` (`--arm-after S`) arms the vehicle once at that simulated time, standing in for the pilot
  who arms it from the ground station.
* Messages addressed to another system or component (target_system not 0 / MAV_SYSID, target_component
  not 0 / 1) are not processed (S: libraries/GCS_MAVLink/MAVLink_routing.cpp), counted `not_for_us`.

The lockstep handshake: a step is a question when it sends an odometry pair (ATTITUDE_QUATERNION and
LOCAL_POSITION_NED with the same time_boot_ms); its answer is the first RC_CHANNELS_OVERRIDE addressed to
this vehicle that arrives after it (whatever its sysid: a refused override ends the wait too, with no
effect on the outputs). A step that sends no pair (nothing requested, no EKF origin yet, a lower stream
rate, a dropped sample) is no question and is paced on the wall clock, as ArduSub would run. Realtime
pacing: the wall clock throughout, every message handled as it arrives.

Not emulated: ArduSub's mixer and flight modes, MANUAL_CONTROL, REQUEST_DATA_STREAM, MAVLink FTP,
COMMAND_INT, MAV_CMD_DO_MOTOR_TEST, the GCS / pilot-input fail-safes, signing. Time is the simulated
time of the step (time_boot_ms = step time in ms): stream rates above the step rate are limited to it.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as APM

from runtime.events import event
from vehicle.kinematics import euler_to_quaternion, rotation
from vehicle.params import ConfigError
from wire.mavlink import M, heartbeat, statustexts, wait_readable

log = logging.getLogger("sitl.ardusub")

UINT16_MAX = 65535
MAV_TYPE_SUBMARINE = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MODE_MANUAL = 19                               # ArduSub custom_mode MANUAL
COMPONENT = 1                                  # MAV_COMP_ID_AUTOPILOT1
MOTOR_FUNCTIONS = range(33, 41)                # SRV_Channel k_motor1..8
RCIN_FUNCTIONS = range(51, 67)                 # SRV_Channel k_rcin1..16
PASSTHROUGH_FUNCTIONS = [59 + i for i in range(8)]   # RCIN9..RCIN16 on SERVO1..8
MIN_INTERVAL_US = 5000                         # 200 Hz: the measured cap
N_OUTPUTS = 16
N_RC = 18

ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW = 30, 31, 32, 36
AHRS2, SIMSTATE = 178, 164
#: messages this emulation has an ap_message for (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE accept them)
STREAMABLE = (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW, AHRS2, SIMSTATE)
#: default streams when nothing was requested (interval us; M: ~9.7 Hz / ~1.9 Hz)
DEFAULT_INTERVAL_US = {ATTITUDE: 100_000, AHRS2: 100_000, SIMSTATE: 100_000, SERVO_OUTPUT_RAW: 500_000}

_P_INT8, _P_INT16, _P_INT32, _P_REAL32 = (M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_INT32,
                                          M.MAV_PARAM_TYPE_REAL32)
#: a fixed, arbitrary home for AHRS2 / SIMSTATE (degrees)
HOME_LAT, HOME_LNG = 47.0, 8.0


def default_parameters(sysid: int = 1, gcs_sysid: int = 255, passthrough: bool = False,
                       rc_override_time_s: float = 3.0) -> dict[str, tuple[float, int]]:
    """ArduSub 4.7-dev's parameters that matter to a companion (M: names and defaults), name -> (value, type)."""
    p: dict[str, tuple[float, int]] = {
        "MAV_SYSID": (float(sysid), _P_INT16),
        "MAV_GCS_SYSID": (float(gcs_sysid), _P_INT16),
        "FS_PILOT_INPUT": (2.0, _P_INT8),
        "FS_GCS_ENABLE": (2.0, _P_INT8),
        "ARMING_CHECK": (448.0, _P_INT32),
        "RC_OVERRIDE_TIME": (float(rc_override_time_s), _P_REAL32),
        "FRAME_CONFIG": (2.0, _P_INT8),
    }
    for n in range(1, N_OUTPUTS + 1):
        if n <= 8:
            fn = PASSTHROUGH_FUNCTIONS[n - 1] if passthrough else MOTOR_FUNCTIONS[n - 1]
        else:
            fn = 0
        p[f"SERVO{n}_FUNCTION"] = (float(fn), _P_INT16)
        p[f"SERVO{n}_MIN"] = (1100.0, _P_INT16)
        p[f"SERVO{n}_MAX"] = (1900.0, _P_INT16)
        p[f"SERVO{n}_TRIM"] = (1500.0, _P_INT16)
    return p


@dataclass
class Counters:
    overrides_rx: int = 0              # RC_CHANNELS_OVERRIDE addressed to us
    overrides_accepted: int = 0        # ... from MAV_GCS_SYSID
    overrides_refused: int = 0         # ... from another sysid (no effect)
    override_fields_ignored: int = 0   # channel values set on channels no output passes through
    lapses: int = 0                    # channel overrides that lapsed after RC_OVERRIDE_TIME
    hil_actuator_controls_ignored: int = 0
    not_for_us: int = 0
    commands_rx: int = 0               # COMMAND_LONG handled
    params_set: int = 0
    refused_sysids: dict = field(default_factory=dict)


class ArduSubEmulation:
    """ArduSub's MAVLink surface for `SitlServer`: streams out, parameters, commands and RC overrides in,
    servo outputs (PWM) to the plant. Also the step loop's command source (see `sitl.sources`)."""
    name = "ardusub"
    takes_mavlink = True                       # the link is read here, not by the server

    def __init__(self, link, n_thrusters: int, step_us: float, keeps_newest: bool, origin_delay_s: float = 5.0,
                 passthrough: bool = False, gcs_sysid: int = 255, rc_override_time_s: float = 3.0,
                 sysid: int = 1, arm_after_s: float | None = None, clock=time.perf_counter):
        if not 1 <= n_thrusters <= 8:
            raise ConfigError(f"vehicle: the ArduSub emulation drives SERVO1..8, got {n_thrusters} thrusters")
        if not (origin_delay_s >= 0 and math.isfinite(origin_delay_s)):
            raise ConfigError("origin-delay: must be >= 0")
        if not 1 <= gcs_sysid <= 255:
            raise ConfigError("gcs-sysid: must be in 1..255")
        self.link = link
        self.n = int(n_thrusters)
        self.step_us = float(step_us)
        self.keeps_newest = bool(keeps_newest)
        self.origin_delay_us = origin_delay_s * 1e6
        if arm_after_s is not None and not (arm_after_s >= 0 and math.isfinite(arm_after_s)):
            raise ConfigError("arm-after: must be >= 0")
        self.arm_after_us = None if arm_after_s is None else arm_after_s * 1e6   # the pilot arms (GCS)
        self.sysid = int(sysid)
        self.clock = clock
        self.params = default_parameters(sysid, gcs_sysid, passthrough, rc_override_time_s)
        self.armed = False
        self.now_us = 0                        # simulated time of the current step (time_boot = 0 at step 0)
        self._eta = np.zeros(6)                # the state the streams report (set_state)
        self._nu = np.zeros(6)
        self.origin_set = False
        self.intervals: dict[int, int] = dict(DEFAULT_INTERVAL_US)   # msg id -> interval us (absent: off)
        self._next_due: dict[int, float] = {}
        self.rc_value = [0] * N_RC             # override value per RC channel (0 = none)
        self.rc_time_us = [0] * N_RC           # when it was last set
        self._in_force = [False] * N_RC
        self.set_servo = [0] * N_OUTPUTS       # DO_SET_SERVO values on function-0 outputs
        self.outputs = np.zeros(N_OUTPUTS)
        self.c = Counters()
        # command-source protocol
        self.late = 0
        self.commands_rx = 0
        self.bad_commands = 0
        self.answered_at: float | None = None
        self._question = False
        self._idle_until: float | None = None
        self._next_hb = 0.0
        self.statustexts_rx: list[str] = []
        self.statustexts_tx: list[str] = []

    # ---- parameters ---------------------------------------------------------------------------------------
    def param(self, name: str) -> float:
        return self.params[name][0]

    @property
    def gcs_sysid(self) -> int:
        return int(self.param("MAV_GCS_SYSID"))

    def function(self, output: int) -> int:
        """SERVOn_FUNCTION of output n (1-based)."""
        return int(self.param(f"SERVO{output}_FUNCTION"))

    def _param_value(self, name: str):
        names = list(self.params)
        v, t = self.params[name]
        return M.MAVLink_param_value_message(name.encode(), float(v), t, len(names), names.index(name))

    # ---- sending ------------------------------------------------------------------------------------------
    def _send(self, msg):
        self.link.send(msg)

    def statustext(self, severity: int, text: str):
        if len(self.statustexts_tx) < 1000:
            self.statustexts_tx.append(text)
        for m in statustexts(severity, text):
            self._send(m)

    def heartbeat_if_due(self, now: float):
        if now < self._next_hb:
            return
        base = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0))
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        self._send(heartbeat(MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA, base, MODE_MANUAL, status))
        self._next_hb = now + 1.0

    def _ack(self, command: int, result: int, m):
        self._send(M.MAVLink_command_ack_message(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    # ---- receiving ----------------------------------------------------------------------------------------
    def _for_us(self, m) -> bool:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, COMPONENT):
            self.c.not_for_us += 1
            return False
        return True

    def service(self) -> int:
        """Read and handle everything pending on the link (non-blocking). Returns the number of
        RC_CHANNELS_OVERRIDE addressed to us that were handled."""
        n_over = 0
        for m in self.link.read():
            mid = m.get_msgId()
            if mid == M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE:
                if self._for_us(m):
                    self._override(m)
                    n_over += 1
            elif mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
                if self._for_us(m):
                    self._command(m)
            elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
                if self._for_us(m):
                    for name in self.params:
                        self._send(self._param_value(name))
            elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
                if self._for_us(m):
                    self._param_read(m)
            elif mid == M.MAVLINK_MSG_ID_PARAM_SET:
                if self._for_us(m):
                    self._param_set(m)
            elif mid == M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                self.c.hil_actuator_controls_ignored += 1      # no handler in ArduSub: no ACK, no effect
            elif mid == M.MAVLINK_MSG_ID_STATUSTEXT:
                txt = m.text.decode(errors="replace") if isinstance(m.text, (bytes, bytearray)) else str(m.text)
                if len(self.statustexts_rx) < 1000:
                    self.statustexts_rx.append(txt)
                event(log, "statustext", severity=m.severity, text=txt)
        return n_over

    @staticmethod
    def _param_name(m) -> str:
        pid = m.param_id
        if isinstance(pid, (bytes, bytearray)):
            pid = pid.decode(errors="replace")
        return pid.rstrip("\x00")

    def _param_read(self, m):
        names = list(self.params)
        name = self._param_name(m)
        if m.param_index >= 0:
            if m.param_index < len(names):
                self._send(self._param_value(names[m.param_index]))
            return
        if name in self.params:
            self._send(self._param_value(name))
        # unknown name: no answer

    def _param_set(self, m):
        name = self._param_name(m)
        if name not in self.params:
            return                                          # unknown: no PARAM_VALUE
        v = float(m.param_value)
        if not math.isfinite(v):
            return
        _, t = self.params[name]
        if t != _P_REAL32:
            v = float(round(v))
        if name == "MAV_SYSID":
            # stored; like the firmware, the vehicle keeps its system id until it reboots
            pass
        self.params[name] = (v, t)
        self.c.params_set += 1
        event(log, "ardusub_param_set", name=name, value=v, sysid=m.get_srcSystem())
        self._send(self._param_value(name))

    def _command(self, m):
        self.c.commands_rx += 1
        cmd = m.command
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = m.param1 >= 0.5
            if arm != self.armed:
                self.armed = arm
                event(log, "ardusub_armed" if arm else "ardusub_disarmed", sysid=m.get_srcSystem())
            self._ack(cmd, M.MAV_RESULT_ACCEPTED, m)
            self._next_hb = 0.0                          # the new state in the next heartbeat
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._set_interval(m)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            mid = int(m.param1)
            if mid in STREAMABLE and (mid != LOCAL_POSITION_NED or self.origin_set):
                self._ack(cmd, M.MAV_RESULT_ACCEPTED, m)
                self._send_stream(mid)
            else:
                self._ack(cmd, M.MAV_RESULT_FAILED, m)
        elif cmd == M.MAV_CMD_DO_SET_SERVO:
            ch = int(m.param1)
            if not 1 <= ch <= N_OUTPUTS:
                self._ack(cmd, M.MAV_RESULT_FAILED, m)
                return
            fn = self.function(ch)
            if fn != 0 and fn not in RCIN_FUNCTIONS:
                self.statustext(M.MAV_SEVERITY_INFO, f"ServoRelayEvent: Channel {ch} is already in use")
                self._ack(cmd, M.MAV_RESULT_FAILED, m)
                return
            self.set_servo[ch - 1] = int(m.param2)
            self._ack(cmd, M.MAV_RESULT_ACCEPTED, m)
        else:                                            # DO_SET_ACTUATOR and everything else
            self._ack(cmd, M.MAV_RESULT_UNSUPPORTED, m)

    def _set_interval(self, m):
        mid, interval = int(m.param1), float(m.param2)
        if mid not in STREAMABLE:
            self.statustext(M.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({mid})")
            self._ack(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_DENIED, m)
            return
        if interval < 0:                                 # -1: stop
            self.intervals.pop(mid, None)
        elif interval == 0:                              # 0: the default rate
            if mid in DEFAULT_INTERVAL_US:
                self.intervals[mid] = DEFAULT_INTERVAL_US[mid]
            else:
                self.intervals.pop(mid, None)
        else:
            if interval < MIN_INTERVAL_US:
                self.statustext(M.MAV_SEVERITY_WARNING,
                                f"Requested rate for message ID {mid} too fast. Increase SCHED_LOOP_RATE")
                interval = MIN_INTERVAL_US
            self.intervals[mid] = int(interval)
        self._next_due.pop(mid, None)
        self._ack(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED, m)

    def _override(self, m):
        self.c.overrides_rx += 1
        sid = m.get_srcSystem()
        if sid != self.gcs_sysid:
            self.c.overrides_refused += 1
            self.c.refused_sysids[sid] = self.c.refused_sysids.get(sid, 0) + 1
            return
        self.c.overrides_accepted += 1
        passed = {self.function(n) - 50 for n in range(1, N_OUTPUTS + 1) if self.function(n) in RCIN_FUNCTIONS}
        disabled = self.param("RC_OVERRIDE_TIME") == 0
        for i in range(N_RC):
            v = int(getattr(m, f"chan{i + 1}_raw", 0))
            if i < 8:
                if v == UINT16_MAX:                      # ignore the field
                    continue
                value = v                                # 0 releases
            else:
                if v in (0, UINT16_MAX):                 # ignore the field
                    continue
                value = 0 if v == UINT16_MAX - 1 else v  # UINT16_MAX-1 releases
            if disabled:
                continue
            self.rc_value[i] = value
            self.rc_time_us[i] = self.now_us
            if value and (i + 1) not in passed:
                self.c.override_fields_ignored += 1

    # ---- outputs ------------------------------------------------------------------------------------------
    def rc_channel(self, ch: int) -> int:
        """RC channel ch (1-based): the override in force, else the RC input (no receiver: 0)."""
        i = ch - 1
        v = self.rc_value[i]
        if v == 0:
            self._in_force[i] = False
            return 0
        t = self.param("RC_OVERRIDE_TIME")
        live = t < 0 or (t > 0 and self.now_us - self.rc_time_us[i] < t * 1e6)
        if not live:
            if self._in_force[i]:
                self.c.lapses += 1
                event(log, "ardusub_override_lapsed", channel=ch, t=self.now_us * 1e-6)
            self._in_force[i] = False
            self.rc_value[i] = 0
            return 0
        self._in_force[i] = True
        return v

    def update_outputs(self) -> np.ndarray:
        out = np.zeros(N_OUTPUTS)
        for n in range(1, N_OUTPUTS + 1):
            fn = self.function(n)
            if fn in MOTOR_FUNCTIONS:
                out[n - 1] = 1500.0                      # ArduSub's mixer with no pilot input
            elif fn in RCIN_FUNCTIONS:
                v = self.rc_channel(fn - 50)
                out[n - 1] = v if v else self.set_servo[n - 1]
            elif fn == 0:
                out[n - 1] = self.set_servo[n - 1]
        for ch in range(1, N_RC + 1):                    # lapse bookkeeping of channels no output uses
            self.rc_channel(ch)
        self.outputs = out
        return out

    # ---- streams ------------------------------------------------------------------------------------------
    def set_state(self, t_us: int, eta, nu):
        self.now_us = int(t_us)
        self._eta = np.asarray(eta, float)
        self._nu = np.asarray(nu, float)
        if not self.origin_set and self.now_us >= self.origin_delay_us:
            self.origin_set = True
            self.statustext(M.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        if self.arm_after_us is not None and self.now_us >= self.arm_after_us:
            self.arm_after_us = None                     # once: later disarms stand
            if not self.armed:
                self.armed = True
                self._next_hb = 0.0
                event(log, "ardusub_armed", by="arm-after", t=self.now_us * 1e-6)

    def _latlng(self) -> tuple[int, int]:
        if not self.origin_set:
            return 0, 0
        lat = HOME_LAT + math.degrees(self._eta[0] / 6378137.0)
        lng = HOME_LNG + math.degrees(self._eta[1] / (6378137.0 * math.cos(math.radians(HOME_LAT))))
        return int(round(lat * 1e7)), int(round(lng * 1e7))

    def _send_stream(self, mid: int):
        tb = (self.now_us // 1000) & 0xFFFFFFFF
        eta, nu = self._eta, self._nu
        if mid == ATTITUDE:
            self._send(M.MAVLink_attitude_message(tb, *map(float, eta[3:6]), *map(float, nu[3:6])))
        elif mid == ATTITUDE_QUATERNION:
            q = euler_to_quaternion(float(eta[3]), float(eta[4]), float(eta[5]))
            self._send(M.MAVLink_attitude_quaternion_message(tb, *map(float, q), *map(float, nu[3:6])))
        elif mid == LOCAL_POSITION_NED:
            v = rotation(float(eta[3]), float(eta[4]), float(eta[5])) @ nu[:3]
            self._send(M.MAVLink_local_position_ned_message(tb, *map(float, eta[:3]), *map(float, v)))
        elif mid == SERVO_OUTPUT_RAW:
            o = [int(x) for x in self.outputs]
            self._send(M.MAVLink_servo_output_raw_message(self.now_us & 0xFFFFFFFF, 0, *o))
        elif mid == AHRS2:
            lat, lng = self._latlng()
            self._send(APM.MAVLink_ahrs2_message(*map(float, eta[3:6]), float(-eta[2]), lat, lng))
        elif mid == SIMSTATE:
            R = rotation(float(eta[3]), float(eta[4]), float(eta[5]))
            acc = R.T @ np.array([0.0, 0.0, -9.80665])     # specific force at rest, body frame
            lat, lng = self._latlng()
            self._send(APM.MAVLink_simstate_message(*map(float, eta[3:6]), *map(float, acc), *map(float, nu[3:6]),
                                                    lat, lng))

    def send_streams(self) -> bool:
        """Send the messages due at this step. True when the step sent an odometry pair (a question)."""
        half = 0.5 * self.step_us
        sent = set()
        for mid, interval in list(self.intervals.items()):
            if mid == LOCAL_POSITION_NED and not self.origin_set:
                continue
            due = self._next_due.get(mid)
            if due is None or self.now_us + half >= due:
                self._send_stream(mid)
                sent.add(mid)
                nxt = (self.now_us if due is None else due) + interval
                if nxt <= self.now_us + half:
                    nxt = self.now_us + interval
                self._next_due[mid] = nxt
        return ATTITUDE_QUATERNION in sent and LOCAL_POSITION_NED in sent

    # ---- the step loop's endpoint -------------------------------------------------------------------------
    def begin_step(self, t_us: int, eta, nu, drop: bool) -> bool:
        """Step t_us: the (measured) state; send what is due (nothing when the sample is dropped).
        Returns True when the step is a question (an odometry pair went out)."""
        self.set_state(t_us, eta, nu)
        self.update_outputs()
        self._question = False if drop else self.send_streams()
        return self._question

    def wait_ready(self, timeout_s: float) -> bool:
        return True

    def start(self) -> None:
        self._idle_until = None

    def collect(self, deadline: float | None, stopped: Callable[[], bool]) -> None:
        """Before the step: handle what arrived (overrides here answer no question: late). Lockstep: a
        step after one that was no question waits out its wall-clock period first."""
        if deadline is None and self._idle_until is not None:
            deadline = self._idle_until
        self._idle_until = None
        self.late += self.service()
        while deadline is not None and not stopped():
            rem = deadline - self.clock()
            if rem <= 0:
                break
            if wait_readable([self.link], rem):
                self.late += self.service()

    def answer(self, t_us: int, t_sent: float, timeout_s: float, stopped) -> bool:
        self.answered_at = None
        deadline = t_sent + timeout_s
        while not stopped():
            if self.service() > 0:
                self.commands_rx += 1
                self.answered_at = self.clock()
                return True
            rem = deadline - self.clock()
            if rem <= 0:
                break
            wait_readable([self.link], rem)
        return False

    def command(self) -> tuple[np.ndarray, bool]:
        """Servo outputs SERVO1..n (PWM us) and the armed state."""
        out = self.update_outputs()
        return out[: self.n].copy(), self.armed

    def after_advance(self, thrust) -> None:
        if not self._question:
            self._idle_until = self.clock() + self.step_us * 1e-6
        self.heartbeat_if_due(self.clock())

    def info(self) -> dict:
        return {"autopilot": "ardusub", "sysid": self.sysid, "gcs_sysid": self.gcs_sysid,
                "origin_delay_s": self.origin_delay_us * 1e-6,
                "servo_functions": [self.function(n) for n in range(1, 9)]}

    def stats(self) -> dict:
        c = self.c
        return {"overrides_rx": c.overrides_rx, "overrides_accepted": c.overrides_accepted,
                "overrides_refused": c.overrides_refused, "override_fields_ignored": c.override_fields_ignored,
                "lapses": c.lapses, "hil_actuator_controls_ignored": c.hil_actuator_controls_ignored,
                "not_for_us": c.not_for_us, "commands_rx": c.commands_rx, "params_set": c.params_set,
                "refused_sysids": {str(k): v for k, v in c.refused_sysids.items()},
                "armed": self.armed, "origin_set": self.origin_set,
                "intervals_us": {str(k): v for k, v in self.intervals.items()},
                "servo_functions": [self.function(n) for n in range(1, 9)],
                "statustexts_sent": self.statustexts_tx[-20:]}
