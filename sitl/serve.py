"""`rt-sitl serve`: the plant as its own process, speaking MAVLink 2 over UDP.

    rt-sitl serve [--scenario paper|PATH] [--seed N] [--duration S] [--url udpin:127.0.0.1:14560]
                  [--mode lockstep|realtime] [--rate HZ] [--timeout S] [--record truth.npz] [--ready]
                  [--commands mavlink|can] [--can-transport slcan|socketcan] [--can-channel vcan0]
                  [--can-port P] [--esc-status-rate 20] [--can-capture frames.npz] [--jit auto|on|off]
                  [--codec lean|pymavlink]

Sends HEARTBEAT (1 Hz wall) and ODOMETRY (#331) at the odometry rate (default: the scenario's control
rate, 100 Hz): frame_id LOCAL_NED (or LOCAL_FRD with --frame frd), child_frame_id BODY_FRD, the body-to-NED
quaternion, body velocities and rates, covariances unknown (NaN), time_usec = simulated time on the
integer-microsecond grid round(k * 1e6 / rate) (per step, never accumulated: no drift at e.g. 300 Hz).
Receives HIL_ACTUATOR_CONTROLS (#93): controls[0:n] = normalised thruster commands, time_usec = the
ODOMETRY time_usec they answer.

lockstep  after each ODOMETRY wait (up to --timeout wall seconds) for the command answering it, then
          advance the plant one period with it. A timeout counts `missing` and holds the last command;
          a command for an older time_usec counts `late` and is dropped.
realtime  wall-clock paced; each period applies the newest command received (`missing` when none
          arrived during the period).

--commands can: the thruster commands come as DroneCAN RawCommand from emulated ESCs on a CAN bus instead
(`sitl.can_commands.CanCommandPort`: an slcan adapter emulation on 127.0.0.1, or SocketCAN), odometry and
everything else stay on MAVLink. The lockstep handshake is then the RawCommand transfer itself: the daemon
sends exactly one per ODOMETRY it processes, so the first RawCommand decoded after an ODOMETRY was sent is
its answer (frames that arrived before are decoded first, so an older transfer is never taken for it).
HIL_ACTUATOR_CONTROLS that still arrive (rtd with output = "both") are counted and ignored. The ESCs
publish esc.Status (default 20 Hz each, on the wall clock) with the plant's actual thrust.

Sensor noise and odometry drop-outs come from the scenario's [sensors] table (stream 4 of its seed;
--no-sensor-errors turns them off). A dropped ODOMETRY is not sent and the plant advances on the held
command without waiting. Bias, latency_s, odometry_rate_hz, outages and attitude_rate_hz (split AHRS/DVL
streams: ATTITUDE_QUATERNION + position-only ODOMETRY) go through `SensorStreams`, on the in-process model's
draws; in lockstep a stream rtd ticks on must come every step (`lockstep_refusal`). docs/daemon.md
"Sensors over MAVLink". The true state of every step is recorded (--record) for the demo's summary.
The scenario's [[pushes]] act on the plant at their step, as in `rt-sitl run`.

--jit auto (default) compiles the plant with numba when it is importable (on: required, off: plain Python);
sitl.cli sets RT_JIT from it before the plant is imported, and one period runs before READY (`plant_mode`).

--codec lean (default): on an unsigned UDP link the step loop's two messages go through wire/fastlink.py
(ODOMETRY encoded, HIL_ACTUATOR_CONTROLS decoded; byte-identical to pymavlink, so the run is the same bit for
bit), everything else through pymavlink; pymavlink: pymavlink for every frame (the codec before issue 13).
In lockstep the answer is waited for with one poll() on the link's descriptor per wake-up (registered once)
and read one datagram at a time; the noise draw and the measured state use buffers allocated once, the true
state and thrust are written straight into the record's rows. With --codec lean every other frame on the
link (rtd's telemetry on the vehicle link: NAMED_VALUE_FLOAT etc., ~1.4 datagrams a step in the demo) is
only CRC-checked and counted (`wire.fastlink.skim_decoder`), never unpacked; STATUSTEXT is parsed by pymavlink
(logged, kept in the statistics), frames that fail the check are pymavlink's to parse or count.
"""
from __future__ import annotations

import json
import logging
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np

from runtime.events import event
from wire import fastlink
from wire.mavlink import M, MAV_COMP_ID_VIO, Link, LinkError, heartbeat, odometry, wait_readable
from vehicle.kinematics import euler_to_quaternion
from vehicle.params import ConfigError

from sitl.pacing import MODES, StepStatus, make_pacing
from sitl.sources import CanCommands, MavlinkCommands

log = logging.getLogger("sitl.serve")

CODECS = ("lean", "pymavlink")
#: what the step loop reads in full through pymavlink (`_read_link`); every other message with a known
#: CRC_EXTRA is only verified (`wire.fastlink.skim_decoder`) under --codec lean
PARSED_IDS = (M.MAVLINK_MSG_ID_STATUSTEXT,)


def skim_decoder():
    """The lean decoder of rt-sitl serve's link: ODOMETRY / HIL_ACTUATOR_CONTROLS decoded, STATUSTEXT left to
    pymavlink, any other message of the dialect verified (CRC) and counted without unpacking its payload."""
    return fastlink.skim_decoder({mid: cls.crc_extra for mid, cls in M.mavlink_map.items()}, PARSED_IDS)
#: the link's counters in the statistics (DONE, the record's meta): what arrived, what the lean codec took
LINK_COUNTERS = ("rx_datagrams", "rx_msgs", "rx_lean", "tx_msgs", "tx_errors")

#: ODOMETRY q of the split streams' position message: q[0] NaN = no attitude in this message
NO_ATTITUDE = (math.nan, 0.0, 0.0, 0.0)

# the status codes as plain ints: an IntEnum written into (or compared with) a numpy array costs numpy's
# attribute probes of the enum object (~5 us per step)
ST_OK, ST_MISSING, ST_DROPPED, ST_HELD, ST_IDLE = (int(StepStatus.OK), int(StepStatus.MISSING),
                                                   int(StepStatus.DROPPED), int(StepStatus.HELD),
                                                   int(StepStatus.IDLE))


#: what became of the sample a step delivers (`SensorStreams`): sent, lost to a drop-out, lost in an outage
SENT, DROPPED_SAMPLE, LOST_SAMPLE = 0, 1, 2


class SensorStreams:
    """The scenario's [sensors] over MAVLink (`rt-sitl serve`): what the in-process model
    (sitl.environment.SensorModel) delivers, as messages, on the same draws.

    Per step k (plant time t = k dt), in SensorModel.measure's order and with its draws from the same
    generator (stream 4): when an odometry sample is due (every step, or the first step at or after each
    multiple of 1/odometry_rate_hz) a drop-out draw rng.random() when dropout_probability > 0; then, if not
    dropped, (x + rng.standard_normal(12) * noise) + bias; a sample taken in an outage window is lost. With
    attitude_rate_hz > 0 the attitude stream then draws the same way on its own grid (drop-out, then
    rng.standard_normal(6) on attitude and rates); the outages are the position stream's (the DVL's).
    A sample measured at t is delivered at the first step at or after t + latency_s, stamped with its
    measurement time (its step's time_usec); drop-outs and outage losses are delivered as markers, so a
    step knows why it has nothing to send. Pure: no I/O.

    `step(k, t, x)` -> (odometry, attitude): the samples delivered at step k, each (kind, k_sample,
    values) with kind SENT (values: 12 floats eta | nu, or 6: attitude | rates), DROPPED_SAMPLE or
    LOST_SAMPLE (values None), in measurement order."""

    def __init__(self, spec, rng: np.random.Generator, dt: float):
        self.rng = rng
        self.dt = float(dt)
        self.noise = spec.noise
        self.any_noise = bool(np.any(self.noise))
        self.bias = spec.bias
        self.noise6 = np.concatenate((self.noise[3:6], self.noise[9:]))
        self.bias6 = np.concatenate((self.bias[3:6], self.bias[9:]))
        self.p_drop = float(spec.dropout_probability)
        self.latency = float(spec.latency_s)
        self.rate = float(spec.odometry_rate_hz)
        self.att_rate = float(spec.attitude_rate_hz)
        self.split = self.att_rate > 0
        self.outages = tuple(tuple(w) for w in spec.outages)
        self._next = 0.0
        self._next_att = 0.0
        self._queue: list = []          # (deliver_at, kind, k_sample, values), in measurement order
        self._att_queue: list = []
        self.samples = self.dropped = self.lost_in_outage = 0
        self.attitude_samples = self.attitude_dropped = 0

    def in_outage(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.outages)

    @staticmethod
    def _grid_due(t: float, rate: float, nxt: float):
        """(due, next grid time) of a stream at `rate` (0: every step), as SensorModel's grid."""
        if rate <= 0:
            return True, nxt
        if t + 1e-9 >= nxt:
            period = 1.0 / rate
            return True, (math.floor((t + 1e-9) / period) + 1) * period
        return False, nxt

    @staticmethod
    def _deliver(queue: list, t: float) -> list:
        out = []
        while queue and queue[0][0] <= t + 1e-9:
            out.append(queue.pop(0)[1:])
        return out

    def step(self, k: int, t: float, x) -> tuple[list, list]:
        rng = self.rng
        due, self._next = self._grid_due(t, self.rate, self._next)
        if due:
            self.samples += 1
            if self.p_drop > 0 and rng.random() < self.p_drop:
                self.dropped += 1
                self._queue.append((t + self.latency, DROPPED_SAMPLE, k, None))
            else:
                v = x + rng.standard_normal(12) * self.noise if self.any_noise else x
                v = v + self.bias
                if self.in_outage(t):
                    self.lost_in_outage += 1
                    self._queue.append((t + self.latency, LOST_SAMPLE, k, None))
                else:
                    self._queue.append((t + self.latency, SENT, k, v.tolist()))
        odo = self._deliver(self._queue, t)
        if not self.split:
            return odo, []
        due, self._next_att = self._grid_due(t, self.att_rate, self._next_att)
        if due:
            self.attitude_samples += 1
            if self.p_drop > 0 and rng.random() < self.p_drop:
                self.attitude_dropped += 1
                self._att_queue.append((t + self.latency, DROPPED_SAMPLE, k, None))
            else:
                a = np.concatenate((x[3:6], x[9:]))
                if self.any_noise:
                    a = a + rng.standard_normal(6) * self.noise6
                a = a + self.bias6
                self._att_queue.append((t + self.latency, SENT, k, a.tolist()))
        return odo, self._deliver(self._att_queue, t)

    def stats(self) -> dict:
        return {"samples": self.samples, "dropped": self.dropped, "lost_in_outage": self.lost_in_outage,
                "attitude_samples": self.attitude_samples, "attitude_dropped": self.attitude_dropped,
                "latency_s": self.latency, "odometry_rate_hz": self.rate, "attitude_rate_hz": self.att_rate,
                "split": self.split}


def lockstep_refusal(spec, rate_hz: float) -> str | None:
    """Why `rt-sitl serve` cannot run these [sensors] in lockstep at `rate_hz` steps per second (None: it
    can): rtd ticks on each message of the stream it ticks on (`SensorSpec.udp_unsupported`), so a stream
    slower than the control rate could not tick it every control step. The message names the key and the
    ways out."""
    if spec.attitude_rate_hz > 0 and rate_hz > 1000.0:
        # the attitude stream's time is ATTITUDE_QUATERNION.time_boot_ms, whole milliseconds: above 1 kHz two
        # steps would carry the same time and rtd would take the second for a repeat
        return (f"control_rate_hz: {rate_hz:g} Hz with sensors.attitude_rate_hz (split streams) in lockstep: the "
                f"tick's time is ATTITUDE_QUATERNION.time_boot_ms, whole milliseconds, so at most 1000 Hz")
    bad = spec.udp_unsupported(True, rate_hz)
    if not bad:
        return None
    one = bad[0] == "odometry_rate_hz"
    return (f"sensors.{bad[0]}: {getattr(spec, bad[0]):g} Hz is slower than the {rate_hz:g} Hz control rate: in "
            f"lockstep rtd ticks on each {'ODOMETRY' if one else 'ATTITUDE_QUATERNION'} the SITL sends, so it "
            f"could not tick every control step. Set sensors.attitude_rate_hz >= {rate_hz:g} (an AHRS stream rtd "
            f"ticks on, the position at sensors.odometry_rate_hz; rtd odometry.streams = \"split\") or run on "
            f"the wall clock (rt-sitl serve --mode realtime; rt-sitl demo --realtime)")


def needs_streams(spec) -> bool:
    """Does the [sensors] table need `SensorStreams` (anything beyond white noise and drop-outs, which the
    step loop's own draw applies: the default path, byte for byte as before)?"""
    return bool(np.any(spec.bias) or spec.outages or spec.latency_s > 0 or spec.odometry_rate_hz > 0
                or spec.attitude_rate_hz > 0)


class SitlServer:
    """One step loop (`run`) for every pacing policy (`sitl.pacing`) and command source (`sitl.sources`):
    send ODOMETRY -> wait for / collect the answer as the pacing says -> apply it or hold -> advance the
    plant -> record -> statistics."""

    def __init__(self, sc, link: Link, mode: str = "lockstep", rate_hz: float | None = None,
                 timeout_s: float = 0.5, connect_timeout_s: float = 30.0, sensor_errors: bool = True,
                 frame: str = "ned", clock=time.perf_counter, can=None, autopilot: dict | None = None,
                 codec: str = "lean"):
        if mode not in MODES:
            raise ConfigError(f"mode: expected lockstep or realtime, got {mode!r}")
        if codec not in CODECS:
            raise ConfigError(f"codec: expected lean or pymavlink, got {codec!r}")
        self.codec = codec
        if codec == "pymavlink":
            link.lean_codec = False              # pymavlink decodes and encodes every frame
        self.sc = sc
        self.link = link
        self.mode = mode
        self.rate = float(rate_hz or sc.control_rate_hz)
        if not (self.rate > 0 and math.isfinite(self.rate)):
            raise ConfigError("rate: must be > 0")
        self.dt = 1.0 / self.rate
        refusal = lockstep_refusal(sc.sensors, self.rate) if sensor_errors and mode == "lockstep" else None
        if refusal:
            raise ConfigError(refusal)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.frame_id = M.MAV_FRAME_LOCAL_NED if frame == "ned" else M.MAV_FRAME_LOCAL_FRD
        self.clock = clock
        self.plant = sc.make_plant()
        self.pushes = list(sc.pushes)             # [[pushes]]: applied at their step (`_push_if_due`)
        self.n_thr = self.plant.n_thr
        self.rng = sc.streams()[3]
        s = sc.sensors
        self.noise = np.array([s.position_noise_m] * 3 + [s.attitude_noise_rad] * 3
                              + [s.velocity_noise_m_s] * 3 + [s.rate_noise_rad_s] * 3) if sensor_errors \
            else np.zeros(12)
        self.p_drop = s.dropout_probability if sensor_errors else 0.0
        # bias, latency, rates, outages, split streams: the sensor pipeline (None: the default path's own draw)
        self.streams = SensorStreams(s, self.rng, self.dt) if sensor_errors and needs_streams(s) else None
        if self.streams is not None and autopilot is not None:
            raise ConfigError("sensors: bias, latency_s, odometry_rate_hz, attitude_rate_hz and outages are not "
                              "applied with --autopilot ardusub (its own streams); use --no-sensor-errors")
        self.odometry_sent = self.attitude_sent = 0
        self.steps = int(round(sc.duration_s / self.dt))
        n = self.steps
        self.rec_t = np.zeros(n)
        self.rec_x = np.zeros((n, 12))           # eta | nu of each step (one row written per step)
        self.rec_eta = self.rec_x[:, :6]
        self.rec_nu = self.rec_x[:, 6:]
        self._noisy = bool(np.any(self.noise))
        self._e = np.empty(12)                   # the step's noise draw and measured state: allocated once
        self._x_m = np.empty(12)
        self.rec_f = np.zeros((n, self.n_thr))
        self.rec_u = np.zeros((n, self.n_thr))
        self.rec_status = np.zeros(n, dtype=np.int8)
        self.rec_armed = np.zeros(n, dtype=np.int8)
        self.rec_latency_us = np.full(n, np.nan)
        self.k = 0
        self.cmd = np.zeros(self.n_thr)
        self.cmd_armed = False
        self.missing = 0
        self.dropped = 0
        self.caught_up = 0        # realtime: steps integrated without odometry after an overrun (Realtime.catch_up)
        self.pacing = make_pacing(mode, self.dt, self.timeout_s)
        self.can = can                               # CanCommandPort: commands over CAN (None: MAVLink)
        self.autopilot = None                        # sitl.ardusub.ArduSubEmulation (None: rt-sitl's own surface)
        if autopilot is not None:
            if can is not None:
                raise ConfigError("autopilot: --commands can and --autopilot cannot be combined")
            if self.plant.params.thrusters.pwm is None:
                raise ConfigError(f"autopilot: the scenario's vehicle {self.plant.params.name!r} has no "
                                  "[thrusters.pwm] curve (the autopilot drives its thrusters by PWM)")
            from sitl.ardusub import ArduSubEmulation
            self.autopilot = ArduSubEmulation(link, self.n_thr, 1e6 / self.rate, self.pacing.keeps_newest,
                                              clock=clock, **autopilot)
            self.autopilot.set_state(0, self.plant.eta, self.plant.nu)   # what it reports before the first step
            self.source = self.autopilot
        elif can is not None:
            self.source = CanCommands(can)
        else:
            self.source = MavlinkCommands(self.n_thr, link, self._read_link, self.pacing.keeps_newest, clock)
        if self.autopilot is None and self.lean:
            # the answers decoded by wire.fastlink too; rtd's telemetry on the vehicle link (NAMED_VALUE_FLOAT
            # etc., ~1.4 datagrams a step in the demo) only CRC-checked and counted, never unpacked: the
            # step loop reads nothing of it. STATUSTEXT (logged, kept in the statistics) is pymavlink's.
            link.lean_decode = skim_decoder()
        self.mavlink_commands_ignored = 0
        self.statustexts: list[str] = []
        self._stop = False
        self._next_hb = 0.0
        self.wall_s = 0.0

    def stop(self, *_):
        self._stop = True

    def _stopped(self) -> bool:
        return self._stop

    # counters kept by the command source
    @property
    def late(self) -> int:
        return self.source.late

    @property
    def commands_rx(self) -> int:
        return self.source.commands_rx

    @property
    def bad_commands(self) -> int:
        return self.source.bad_commands

    @property
    def overruns(self) -> int:
        return self.pacing.overruns

    @property
    def lean(self) -> bool:
        """The step loop's ODOMETRY / HIL_ACTUATOR_CONTROLS through wire.fastlink (an unsigned UDP link and
        --codec lean)?"""
        return self.codec == "lean" and self.link.lean_send and self.link.kind in ("udpin", "udpout")

    def t_usec(self, k: int) -> int:
        """time_usec of step k on the integer-microsecond grid: round(k * 1e6 / rate), per step, never
        accumulated (a period that is no whole number of microseconds, e.g. 300 Hz, does not drift)."""
        return int(round(k * 1e6 / self.rate))

    # ---- messages -----------------------------------------------------------------------------------
    def _heartbeat_if_due(self, now: float):
        if self.autopilot is not None:
            self.autopilot.heartbeat_if_due(now)
            return
        if now >= self._next_hb:
            self.link.send(heartbeat(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
            self._next_hb = now + 1.0

    def _read_link(self, count: bool = True, max_datagrams: int = 4096) -> list:
        """Read pending MAVLink messages (non-blocking, at most `max_datagrams` datagrams): STATUSTEXT logged;
        the HIL_ACTUATOR_CONTROLS returned when the command source takes them (counted
        `mavlink_commands_ignored` when it does not, not looked at with count=False)."""
        cmds = []
        for m in self.link.read(max_datagrams):
            mid = m.get_msgId()
            if mid == M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                if not count:
                    continue
                if not self.source.takes_mavlink:
                    self.mavlink_commands_ignored += 1
                    continue
                cmds.append(m)
            elif mid == M.MAVLINK_MSG_ID_STATUSTEXT:
                txt = m.text.decode(errors="replace") if isinstance(m.text, (bytes, bytearray)) else str(m.text)
                if len(self.statustexts) < 1000:
                    self.statustexts.append(txt)
                event(log, "statustext", severity=m.severity, text=txt)
        return cmds

    def _measured(self, x):
        """The measured state (eta | nu + the step's sensor noise, drawn from stream 4) as 12 floats."""
        if self._noisy:
            e, xm = self._e, self._x_m
            self.rng.standard_normal(out=e)
            np.multiply(e, self.noise, out=e)
            np.add(x, e, out=xm)
            return xm.tolist()
        return x.tolist()

    def _send_odometry(self, t_us: int, x) -> float:
        """Step k's ODOMETRY of the true state x (eta | nu) plus noise; returns the wall time it was sent."""
        return self._send_measured(t_us, self._measured(x))

    def _send_measured(self, t_us: int, v) -> float:
        """The ODOMETRY of the measured state v (12 floats, eta | nu) stamped t_us; returns the wall time it
        was sent."""
        quat = euler_to_quaternion(v[3], v[4], v[5])
        link = self.link
        if self.lean:
            buf = fastlink.pack_odometry(link.mav, t_us, v, v[6:], self.frame_id, M.MAV_FRAME_BODY_FRD, quat)
            t_sent = self.clock()
            link.send_frame(buf)
            return t_sent
        buf = link.pack(odometry(t_us, v[:6], v[6:], self.frame_id, M.MAV_FRAME_BODY_FRD, quat))
        t_sent = self.clock()
        link.write(buf)
        return t_sent

    def _send_position(self, t_us: int, v) -> float:
        """The split streams' position ODOMETRY of the measured state v (12 floats; only x, y, z and vx, vy,
        vz are sent): q[0] and the body rates NaN (no attitude in this message); returns the wall time."""
        nu = (v[6], v[7], v[8], math.nan, math.nan, math.nan)
        link = self.link
        self.odometry_sent += 1
        if self.lean:
            buf = fastlink.pack_odometry(link.mav, t_us, v, nu, self.frame_id, M.MAV_FRAME_BODY_FRD, NO_ATTITUDE)
            t_sent = self.clock()
            link.send_frame(buf)
            return t_sent
        buf = link.pack(odometry(t_us, v[:6], nu, self.frame_id, M.MAV_FRAME_BODY_FRD, NO_ATTITUDE))
        t_sent = self.clock()
        link.write(buf)
        return t_sent

    def _send_attitude(self, time_boot_ms: int, a) -> float:
        """The split streams' ATTITUDE_QUATERNION of the measured attitude and rates a (6 floats: phi, theta,
        psi, p, q, r): q1..q4 the body-to-NED quaternion (w, x, y, z), as rtd's ArduPilot source reads it;
        returns the wall time it was sent."""
        quat = euler_to_quaternion(a[0], a[1], a[2])
        link = self.link
        self.attitude_sent += 1
        if self.lean:
            buf = fastlink.pack_attitude_quaternion(link.mav, time_boot_ms, quat, a[3:])
            t_sent = self.clock()
            link.send_frame(buf)
            return t_sent
        buf = link.pack(M.MAVLink_attitude_quaternion_message(int(time_boot_ms), *map(float, quat),
                                                              *map(float, a[3:])))
        t_sent = self.clock()
        link.write(buf)
        return t_sent

    # ---- run ----------------------------------------------------------------------------------------
    def wait_for_peer(self) -> bool:
        """Until a valid frame arrives from the daemon (bounded by connect_timeout_s)."""
        t_end = self.clock() + self.connect_timeout_s
        next_hb = 0.0
        while not self._stop:
            now = self.clock()
            if now >= t_end:
                return False
            if self.autopilot is not None:
                self.autopilot.heartbeat_if_due(now)     # an autopilot answers parameters etc. while it waits
            elif now >= next_hb:
                self.link.send(heartbeat(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_STANDBY))
                next_hb = now + 0.1
            if wait_readable([self.link], min(0.05, t_end - now)):
                before = self.link.rx_msgs
                if self.autopilot is not None:
                    self.autopilot.service()
                else:
                    self._read_link(count=False)
                if self.link.rx_msgs > before:
                    # CAN: the daemon opens its bus before it sends its first frame; give the adapter
                    # emulation the rest of the connect budget to see the channel opened
                    return self.source.wait_ready(max(0.0, t_end - self.clock()))
        return False

    def run(self) -> dict:
        if not self.wait_for_peer():
            raise TimeoutError(f"no MAVLink peer within {self.connect_timeout_s:g} s")
        event(log, "sitl_start", mode=self.mode, rate_hz=self.rate, steps=self.steps, url=self.link.url,
              commands=self.source.name, **self.source.info())
        wall0 = self.clock()
        self._run_steps()
        self.wall_s = self.clock() - wall0
        st = self.stats()
        event(log, "sitl_done", **{k: v for k, v in st.items() if not isinstance(v, (dict, list))})
        return st

    def _record(self, k: int, t: float, status: int):
        """Step k's time, thrust and status (its true state is written by `_begin_step`)."""
        self.rec_t[k] = t
        self.plant.thrust_into(self.rec_f[k])
        self.rec_status[k] = status

    def _begin_step(self, k: int):
        """Record the true state of step k and send its ODOMETRY (unless dropped). Returns (t_us, t_sent,
        status)."""
        t_us = self.t_usec(k)
        x = self.rec_x[k]                                 # eta | nu, written straight into the record
        self.plant.x_into(x)
        if self.streams is not None:
            return self._begin_step_streams(k, t_us, x)
        drop = self.p_drop > 0 and self.rng.random() < self.p_drop
        if self.autopilot is not None:
            if self._noisy:
                e = self.rng.standard_normal(12) * self.noise
                eta_m, nu_m = x[:6] + e[:6], x[6:] + e[6:]
            else:
                eta_m, nu_m = x[:6], x[6:]
            t_sent = self.clock()
            question = self.autopilot.begin_step(t_us, eta_m, nu_m, drop)
            if drop:
                self.dropped += 1
            status = ST_OK if question else ST_DROPPED if drop else ST_IDLE
            self._record(k, t_us * 1e-6, status)
            return t_us, (t_sent if question else None), status
        if drop:
            self.dropped += 1
            self._record(k, t_us * 1e-6, ST_DROPPED)
            return t_us, None, ST_DROPPED
        t_sent = self._send_odometry(t_us, x)
        self._record(k, t_us * 1e-6, ST_OK)               # while the daemon computes
        return t_us, t_sent, ST_OK

    def _begin_step_streams(self, k: int, t_us: int, x):
        """Step k through the sensor pipeline (`SensorStreams`): send what it delivers at this step, stamped
        with each sample's measurement time. One stream: the ODOMETRY is the question (rtd ticks on it).
        Split streams, in the contract's order: the position ODOMETRY first (if one is delivered), then the
        ATTITUDE_QUATERNION, the question (rtd ticks on it and answers time_usec = its time_boot_ms * 1000).
        A step without a question is `dropped` when its sample was lost (drop-out or outage), else `idle`
        (none due: the odometry rate, the first latency_s); the plant then advances on the held command."""
        odo, att = self.streams.step(k, k * self.dt, x)
        split = self.streams.split
        question = t_sent = None
        status = ST_IDLE
        for kind, ks, v in odo:
            if kind != SENT:
                status = status if split else ST_DROPPED
            elif split:
                self._send_position(self.t_usec(ks), v)
            else:
                question = self.t_usec(ks)
                t_sent = self._send_measured(question, v)
                self.odometry_sent += 1
        for kind, ks, a in att:
            if kind != SENT:
                status = ST_DROPPED
            else:
                ms = int(round(self.t_usec(ks) * 1e-3))
                question = ms * 1000
                t_sent = self._send_attitude(ms, a)
        if question is None:
            self._record(k, t_us * 1e-6, status)
            return t_us, None, status
        self._record(k, t_us * 1e-6, ST_OK)
        return question, t_sent, ST_OK

    def _push_if_due(self, k: int):
        """The scenario's [[pushes]] due by step k's time, into the plant (as `rt-sitl run` applies them)."""
        while self.pushes and self.pushes[0].at_s <= k * self.dt + 1e-9:
            self.plant.push(self.pushes.pop(0).delta_nu)

    def _run_steps(self):
        """The step loop: the pacing policy says how long to wait, the command source what arrived."""
        clock, src, pace = self.clock, self.source, self.pacing
        uses_thrust = getattr(src, "uses_thrust", True)   # after_advance gets the thrust (else None: no copy)
        src.start()
        pace.start(clock())
        k = 0
        while k < self.steps:
            if self._stop:
                break
            src.collect(pace.collect_deadline(), self._stopped)
            self._push_if_due(k)
            t_us, t_sent, status = self._begin_step(k)
            sent = t_sent is not None
            answered = sent and src.answer(t_us, t_sent, pace.answer_wait_s, self._stopped)
            if not answered and status != ST_IDLE:     # idle: no question asked, nothing is missing
                counts, status = pace.no_answer(sent, StepStatus(status))
                self.missing += counts
                self.rec_status[k] = int(status)
            if not src.takes_mavlink:
                self._read_link()                     # STATUSTEXT etc. (non-blocking)
            self.cmd, self.cmd_armed = src.command()
            if answered and src.answered_at is not None:
                self.rec_latency_us[k] = (src.answered_at - t_sent) * 1e6
            self.rec_u[k] = self.cmd
            self.rec_armed[k] = self.cmd_armed
            if self.autopilot is not None:           # servo PWM through the vehicle's thruster curve
                self.plant.advance_thrust(self.plant.pwm_thrust(self.cmd), self.dt)
            else:
                self.plant.advance(self.cmd, self.dt)
            src.after_advance(self.plant.thrust if uses_thrust else None)
            self.k = k + 1
            self._heartbeat_if_due(clock())
            pace.end_step(clock())
            k += 1
            for _ in range(min(pace.catch_up(), self.steps - k)):   # realtime overrun: the physics go on
                self._push_if_due(k)
                self.plant.x_into(self.rec_x[k])
                self._record(k, self.t_usec(k) * 1e-6, ST_HELD)
                self.rec_u[k] = self.cmd
                self.rec_armed[k] = self.cmd_armed
                if self.autopilot is not None:
                    self.plant.advance_thrust(self.plant.pwm_thrust(self.cmd), self.dt)
                else:
                    self.plant.advance(self.cmd, self.dt)
                src.after_advance(self.plant.thrust if uses_thrust else None)
                k += 1
                self.k = k
                self.caught_up += 1
                self.missing += 1                     # a step without its answer, as any held one

    # ---- results ------------------------------------------------------------------------------------
    def stats(self) -> dict:
        lat = self.rec_latency_us[: self.k]
        lat = lat[np.isfinite(lat)]
        sim = self.k * self.dt
        return {
            "mode": self.mode, "codec": self.codec, "lean": self.lean, "steps": self.k, "sim_s": round(sim, 6),
            "wall_s": round(self.wall_s, 4),
            "rtf": round(sim / self.wall_s, 3) if self.wall_s > 0 else math.nan,
            "late_commands": self.late, "missing_commands": self.missing,
            "dropped_odometry": self.dropped if self.streams is None else (self.streams.dropped
                                                                           + self.streams.attitude_dropped),
            "bad_commands": self.bad_commands, "commands_rx": self.commands_rx, "overruns": self.overruns,
            "caught_up_steps": self.caught_up,
            "latency_us_p50": round(float(np.percentile(lat, 50)), 1) if lat.size else math.nan,
            "latency_us_p99": round(float(np.percentile(lat, 99)), 1) if lat.size else math.nan,
            "latency_us_max": round(float(np.max(lat)), 1) if lat.size else math.nan,
            "rx_errors": dict(self.link.rx_errors),
            "link": {k: v for k, v in self.link.counters().items() if k in LINK_COUNTERS},
            "commands": self.source.name,
            "mavlink_commands_ignored": self.mavlink_commands_ignored,
            "can": self.source.stats() if self.can is not None else {},
            "autopilot": self.autopilot.stats() if self.autopilot is not None else {},
            "statustexts": self.statustexts[-20:],
            "sensors": {} if self.streams is None else {**self.streams.stats(), "odometry_sent": self.odometry_sent,
                                                        "attitude_sent": self.attitude_sent},
        }

    def save(self, path: Path, extra: dict | None = None):
        k = self.k
        meta = {"scenario": self.sc.name, "seed": self.sc.seed, "dt": self.dt, "mode": self.mode,
                "codec": self.codec,
                "autopilot": "ardusub" if self.autopilot is not None else "",
                "command_unit": "pwm_us" if self.autopilot is not None else "normalised",
                "status_codes": {st.name.lower(): int(st) for st in StepStatus}}
        meta.update(extra or {})
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, t=self.rec_t[:k], eta=self.rec_eta[:k], nu=self.rec_nu[:k],
                            thrust=self.rec_f[:k], command=self.rec_u[:k], status=self.rec_status[:k],
                            armed=self.rec_armed[:k], latency_us=self.rec_latency_us[:k],
                            meta=np.array(json.dumps(meta)))


def load_truth(path) -> dict:
    with np.load(path) as z:
        d = {k: z[k] for k in z.files if k != "meta"}
        d["meta"] = json.loads(str(z["meta"]))
    return d


# ---- CLI --------------------------------------------------------------------------------------------------

def add_parser(sub):
    p = sub.add_parser("serve", help="the plant as its own process (MAVLink 2 over UDP)")
    p.add_argument("--scenario", default="paper", help="'paper' or a scenario TOML file")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="seconds of simulated time")
    p.add_argument("--url", default="udpin:127.0.0.1:14560", help="pymavlink URL (udpin: port 0 = any free)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rate", type=float, default=None, help="odometry rate, Hz (default: scenario control rate)")
    p.add_argument("--timeout", type=float, default=0.5, help="lockstep: wall seconds to wait for a command")
    p.add_argument("--connect-timeout", type=float, default=30.0, help="wall seconds to wait for the daemon")
    p.add_argument("--frame", choices=("ned", "frd"), default="ned", help="ODOMETRY frame_id LOCAL_NED/LOCAL_FRD")
    p.add_argument("--no-sensor-errors", action="store_true", help="ignore the scenario's [sensors] table")
    p.add_argument("--record", type=Path, default=None, help="write the true-state record (.npz) here")
    p.add_argument("--ready", action="store_true",
                   help="print 'READY {json}' on stdout once bound, 'END {json}' when the scenario is over "
                        "and 'DONE {json}' (statistics) after the record is written")
    p.add_argument("--commands", choices=("mavlink", "can"), default="mavlink",
                   help="where thruster commands come from: HIL_ACTUATOR_CONTROLS or DroneCAN RawCommand")
    p.add_argument("--can-transport", choices=("slcan", "socketcan"), default="slcan",
                   help="--commands can: slcan adapter emulation on 127.0.0.1 (default) or a SocketCAN bus")
    p.add_argument("--can-channel", default="vcan0", help="socketcan: the interface (e.g. vcan0)")
    p.add_argument("--can-port", type=int, default=0, help="slcan: TCP port on 127.0.0.1 (0 = a free one)")
    p.add_argument("--esc-status-rate", type=float, default=20.0, help="esc.Status per ESC, Hz (0 = off)")
    p.add_argument("--esc-node-id", type=int, default=60, help="DroneCAN node id of the emulated ESCs")
    p.add_argument("--can-accept-from", type=int, default=10,
                   help="accept RawCommand only from this node id (rtd's can.node_id); 0 = any")
    p.add_argument("--can-capture", type=Path, default=None,
                   help="write every CAN frame received from the daemon to this .npz")
    p.add_argument("--jit", choices=("auto", "on", "off"), default="auto",
                   help="the plant compiled by numba (vehicle.jit): auto = when numba is importable, on = "
                        "required, off = plain Python (same results, slower)")
    p.add_argument("--autopilot", choices=("none", "ardusub"), default="none",
                   help="ardusub: emulate ArduSub's MAVLink surface (streams on request, parameters, "
                        "RC_CHANNELS_OVERRIDE to RCIN-passthrough outputs) in front of the plant")
    p.add_argument("--origin-delay", type=float, default=5.0,
                   help="ardusub: simulated seconds until the EKF has an origin (LOCAL_POSITION_NED); "
                        "real ArduSub SITL: 19-30 s")
    p.add_argument("--passthrough", action="store_true",
                   help="ardusub: start with SERVO1..8_FUNCTION = 59..66 (RCIN9..16) instead of 33..40 (motors)")
    p.add_argument("--gcs-sysid", type=int, default=255, help="ardusub: MAV_GCS_SYSID at start")
    p.add_argument("--rc-override-time", type=float, default=3.0, help="ardusub: RC_OVERRIDE_TIME at start, s")
    p.add_argument("--arm-after", type=float, default=None,
                   help="ardusub: arm the vehicle at this simulated time, s (the pilot arming it; default never)")
    p.add_argument("--codec", choices=CODECS, default="lean",
                   help="the step loop's ODOMETRY / HIL_ACTUATOR_CONTROLS on an unsigned UDP link: lean = "
                        "wire/fastlink.py (byte-identical, faster), pymavlink = pymavlink for every frame")
    p.set_defaults(func=cmd_serve)


def plant_mode(jit: str, sc) -> bool:
    """Check the plant's mode against --jit (sitl.cli set RT_JIT from it before the plant was imported)
    and, compiled, run one period on a throwaway plant so the compile (or the cache load) happens before
    READY, not in the first lockstep step. Returns whether the plant is compiled."""
    from vehicle.jit import JIT_ENABLED

    if jit == "on" and not JIT_ENABLED:
        raise ConfigError("jit: 'on' needs numba (pip install region-tracking[fast]) and RT_JIT not forced "
                          "off before the plant was imported")
    if jit == "off" and JIT_ENABLED:
        raise ConfigError("jit: 'off', but the plant was already compiled in this process (RT_JIT=1)")
    t0 = time.perf_counter()
    if JIT_ENABLED:
        warm = sc.make_plant()
        warm.advance(np.zeros(warm.n_thr), sc.dt)
    event(log, "sitl_plant", jit=jit, compiled=JIT_ENABLED, warmup_s=round(time.perf_counter() - t0, 3))
    return JIT_ENABLED


def cmd_serve(args) -> int:
    from sitl.scenario import load_scenario

    from runtime.events import KeyValueFormatter
    for h in logging.getLogger().handlers:     # one event per line, key=value, as rtd
        h.setFormatter(KeyValueFormatter())
    sc = load_scenario(args.scenario).with_overrides(seed=args.seed, duration_s=args.duration)
    compiled = plant_mode(getattr(args, "jit", "auto"), sc)
    ardusub = getattr(args, "autopilot", "none") == "ardusub"
    try:
        link = Link(args.url, "sitl", 1, M.MAV_COMP_ID_AUTOPILOT1 if ardusub else MAV_COMP_ID_VIO)
    except (LinkError, ValueError) as e:
        raise ConfigError(f"url: {e}") from None
    can = None
    if args.commands == "can":
        from sitl.can_commands import CanCommandPort
        th = sc.vehicle.thrusters
        try:
            can = CanCommandPort(th.count, args.can_transport, args.can_channel, args.can_port,
                                 esc_node_id=args.esc_node_id, accept_from=args.can_accept_from,
                                 status_rate_hz=args.esc_status_rate,
                                 max_thrust_n=float(np.max(th.max_forward_n)) * sc.thrust_scale,
                                 capture=args.can_capture is not None)
        except (OSError, ValueError) as e:
            link.close()
            raise ConfigError(f"can: {e}") from None
    autopilot = None
    if ardusub:
        autopilot = {"origin_delay_s": args.origin_delay, "passthrough": args.passthrough,
                     "gcs_sysid": args.gcs_sysid, "rc_override_time_s": args.rc_override_time,
                     "arm_after_s": args.arm_after}
    try:
        srv = SitlServer(sc, link, args.mode, args.rate, args.timeout, args.connect_timeout,
                         not args.no_sensor_errors, args.frame, can=can, autopilot=autopilot,
                         codec=getattr(args, "codec", "lean"))
    except ConfigError:
        link.close()
        raise
    signal.signal(signal.SIGTERM, srv.stop)
    signal.signal(signal.SIGINT, srv.stop)
    if args.ready:
        info = {"local": link.local_address, "url": args.url, "commands": args.commands,
                "plant_compiled": compiled}
        if srv.autopilot is not None:
            info.update(srv.autopilot.info())
        if can is not None:
            info.update(can.info())
        sys.stdout.write("READY " + json.dumps(info) + "\n")
        sys.stdout.flush()
    code = 0
    try:
        st = srv.run()
        if args.ready:                     # the scenario is over: say so before the (slow) record write
            sys.stdout.write("END " + json.dumps({"steps": srv.k}) + "\n")
            sys.stdout.flush()
    except TimeoutError as e:
        event(log, "sitl_no_peer", logging.ERROR, error=str(e))
        st = srv.stats()
        code = 3
    finally:
        if args.record is not None:
            srv.save(args.record, {"stats": {k: v for k, v in srv.stats().items() if k != "statustexts"}})
        if can is not None:
            if args.can_capture is not None:
                can.drain()                    # frames that came after the last step (rtd's neutral at exit)
                can.save_capture(args.can_capture)
            can.close()
        link.close()
    if args.ready:
        sys.stdout.write("DONE " + json.dumps(st) + "\n")
        sys.stdout.flush()
    return code
