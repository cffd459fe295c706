"""`rt-sitl serve --autopilot ardusub` rejects what ArduSub rejects: the emulation (`sitl.ardusub`) inside
the real step loop (`sitl.serve.SitlServer`, lockstep, in a thread), driven by a pymavlink client
(ArduPilot dialect) over UDP on 127.0.0.1. Each session is a scripted timeline of a few simulated seconds:
the client answers every odometry pair (the lockstep handshake) with the RC_CHANNELS_OVERRIDE its script
gives for that time_boot_ms, and the test checks the servo outputs the plant got (the truth record),
the counters and the replies on the link."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as APM

from sitl.ardusub import UINT16_MAX
from sitl.scenario import scenario_from_dict
from sitl.serve import SitlServer
from wire.mavlink import Link

GCS = 255
RATE = 100.0


def scenario(duration_s: float):
    return scenario_from_dict({
        "name": "bluerov2-still", "duration_s": duration_s, "vehicle": "bluerov2_heavy",
        "initial": {"frame": "ned", "eta": [0.0, 0.0, 2.0, 0.0, 0.0, 0.0]},
        "reference": {"type": "waypoints", "points": [[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]], "speed": 0.1,
                      "yaw": 0.0},
        "model_error": {"max_fraction": 0.0}, "disturbance": {"enabled": False},
        "current": {"enabled": False},
    })


class Session:
    """An emulated ArduSub (server thread) and a client link; `run(script)` plays the script."""

    def __init__(self, duration_s: float, mode: str = "lockstep", **autopilot):
        self.link = Link("udpin:127.0.0.1:0", "sitl", 1, 1)
        ap = {"origin_delay_s": 0.2, "passthrough": False, "gcs_sysid": GCS}
        ap.update(autopilot)
        self.srv = SitlServer(scenario(duration_s), self.link, mode, RATE, timeout_s=0.3,
                              connect_timeout_s=5.0, sensor_errors=False, autopilot=ap)
        port = int(self.link.local_address.rsplit(":", 1)[1])
        self.clients = {}
        for sid in (GCS, 1, 42):
            c = Link(f"udpout:127.0.0.1:{port}", f"client{sid}", sid, 190)
            c.mav = APM.MAVLink(None, srcSystem=sid, srcComponent=190)   # ArduPilot dialect: AHRS2 etc.
            c.mav.robust_parsing = True
            self.clients[sid] = c
        self.rx: list = []
        self.error: BaseException | None = None

    def _serve(self):
        try:
            self.srv.run()
        except BaseException as e:          # surfaced by run()
            self.error = e

    def send(self, msg, sid: int = GCS):
        self.clients[sid].send(msg)

    def run(self, setup, answer, max_wall_s: float = 60.0):
        """setup(): messages sent first (from the GCS); answer(tb_ms) -> [(msg, sid), ...] sent after each
        LOCAL_POSITION_NED (the second of the pair)."""
        th = threading.Thread(target=self._serve, daemon=True)
        th.start()
        gcs = self.clients[GCS]
        gcs.send(APM.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        for m in setup():
            gcs.send(m)
        t_end = time.monotonic() + max_wall_s
        while th.is_alive() and time.monotonic() < t_end:
            for c in self.clients.values():
                for m in c.read():
                    if c is gcs:
                        self.rx.append(m)
                    if c is gcs and m.get_type() == "LOCAL_POSITION_NED":
                        for msg, sid in answer(m.time_boot_ms):
                            self.send(msg, sid)
            time.sleep(0.0005)
        self.srv.stop()
        th.join(10.0)
        for c in self.clients.values():
            c.close()
        self.link.close()
        assert self.error is None, self.error
        assert not th.is_alive()
        return self

    # views
    def of(self, kind: str) -> list:
        return [m for m in self.rx if m.get_type() == kind]

    def acks(self) -> dict[int, int]:
        return {m.command: m.result for m in self.of("COMMAND_ACK")}

    def texts(self) -> list[str]:
        """STATUSTEXT, chunks (MAVLink 2 id / chunk_seq) joined."""
        out, chunks = [], {}
        for m in self.of("STATUSTEXT"):
            if m.id == 0:
                out.append(m.text)
            else:
                chunks.setdefault(m.id, []).append((m.chunk_seq, m.text))
        out += ["".join(t for _, t in sorted(c)) for c in chunks.values()]
        return out

    def window(self, t0: float, t1: float) -> np.ndarray:
        t = self.srv.rec_t[: self.srv.k]
        return (t > t0) & (t < t1)


def override(ch9_16, target=1):
    """RC_CHANNELS_OVERRIDE: channels 1-8 ignored (UINT16_MAX), 9-16 as given, 17-18 ignored (0)."""
    return APM.MAVLink_rc_channels_override_message(target, 1, *([UINT16_MAX] * 8), *ch9_16, 0, 0)


def cmd(command, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return APM.MAVLink_command_long_message(1, 1, command, 0, *p)


def interval(mid, us):
    return cmd(APM.MAV_CMD_SET_MESSAGE_INTERVAL, mid, us)


def test_passthrough_overrides_sysid_lapse_and_field_semantics():
    """SERVO1..8 = RCIN9..16, disarmed throughout. 0.2-0.7 s: the GCS overrides ch 9 = 1700 (thruster 1)
    and sends HIL_ACTUATOR_CONTROLS full on; 0.7-1.5 s: only overrides from sysid 1 (refused), so the GCS's
    lapse RC_OVERRIDE_TIME = 0.5 s after it was last set; 1.5-2.0 s: 1550 on all, then ch 9 = 0 (ignore),
    ch 10 = UINT16_MAX (ignore), ch 11 = UINT16_MAX-1 (release)."""
    s = Session(2.0, passthrough=True)

    def setup():
        return [interval(31, 10000), interval(32, 10000),
                APM.MAVLink_param_set_message(1, 1, b"RC_OVERRIDE_TIME", 0.5, APM.MAV_PARAM_TYPE_REAL32)]

    def answer(tb):
        if tb < 700:
            hil = APM.MAVLink_hil_actuator_controls_message(tb * 1000, [1.0] * 16, 128, 1)
            return [(hil, GCS), (override([1700] + [1500] * 7), GCS)]
        if tb < 1500:
            return [(override([1900] * 8), 1)]
        if tb < 1600:
            return [(override([1550] * 8), GCS)]
        return [(override([0, UINT16_MAX, UINT16_MAX - 1] + [1550] * 5), GCS)]

    s.run(setup, answer)
    srv, st = s.srv, s.srv.autopilot.stats()
    u, f = srv.rec_u[: srv.k], srv.rec_f[: srv.k]
    assert srv.k == 200 and srv.missing == 0
    assert not srv.rec_armed[: srv.k].any()                        # never armed ...
    w = s.window(0.3, 1.15)
    assert np.all(u[w, 0] == 1700) and np.all(u[w, 1:] == 1500)     # ... yet the passthrough drives thruster 1
    assert np.all(f[s.window(0.45, 1.15), 0] > 12.0)                # 51.48 * 0.5^2 = 12.9 N after the lag
    assert np.all(f[s.window(0.0, 1.5), 1:] == 0.0)                 # HIL_ACTUATOR_CONTROLS: no effect
    assert st["hil_actuator_controls_ignored"] >= 45
    assert st["overrides_refused"] >= 75 and st["refused_sysids"] == {"1": st["overrides_refused"]}
    assert np.all(u[s.window(1.25, 1.5)] == 0)                      # lapsed: RC input = no pulse
    assert st["lapses"] == 8
    w = s.window(1.65, 2.0)
    assert np.all(u[w, 0] == 1550) and np.all(u[w, 1] == 1550)      # 0 / UINT16_MAX: field ignored
    assert np.all(u[w, 2] == 0)                                     # UINT16_MAX-1: released
    assert np.all(u[w, 3:] == 1550)
    assert st["override_fields_ignored"] == 0                       # every channel passed through
    values = {m.param_id: m.param_value for m in s.of("PARAM_VALUE")}
    assert values["RC_OVERRIDE_TIME"] == pytest.approx(0.5)


def test_realtime_overrides_as_they_arrive():
    """Realtime pacing: overrides are applied as they arrive; the GCS's until 0.5 s, then sysid 42's
    (refused), so the GCS's lapse RC_OVERRIDE_TIME = 0.3 s later."""
    s = Session(1.4, mode="realtime", passthrough=True, rc_override_time_s=0.3)

    def answer(tb):
        return [(override([1700] * 8), GCS)] if tb < 500 else [(override([1300] * 8), 42)]

    s.run(lambda: [interval(31, 10000), interval(32, 10000)], answer)
    srv, st = s.srv, s.srv.autopilot.stats()
    u = srv.rec_u[: srv.k]
    assert np.all(u[s.window(0.3, 0.5)] == 1700)
    assert not np.any(u == 1300)
    assert np.all(u[s.window(0.9, 1.4)] == 0) and st["lapses"] == 8
    assert st["overrides_refused"] > 0 and set(st["refused_sysids"]) == {"42"}


def test_motor_functions_odometry_denied_rates_capped_commands():
    """Default SERVOn_FUNCTION = 33..40: overrides of ch 9-16 reach no thruster (outputs stay 1500). ODOMETRY
    interval DENIED, REQUEST_MESSAGE(331) FAILED, a 400 Hz request capped at 200 Hz, DO_SET_ACTUATOR
    UNSUPPORTED, DO_SET_SERVO on a motor channel FAILED, HEARTBEAT identity and armed flag, parameters."""
    s = Session(1.5, origin_delay_s=0.5)

    def setup():
        return [cmd(APM.MAV_CMD_REQUEST_MESSAGE, 30),                # answered even before the first step
                interval(31, 2500), interval(32, 10000), interval(331, 10000),
                cmd(APM.MAV_CMD_REQUEST_MESSAGE, 331), cmd(APM.MAV_CMD_DO_SET_ACTUATOR, 0.5),
                cmd(APM.MAV_CMD_DO_SET_SERVO, 1, 1700), cmd(APM.MAV_CMD_COMPONENT_ARM_DISARM, 1),
                APM.MAVLink_param_request_read_message(1, 1, b"MAV_GCS_SYSID", -1),
                APM.MAVLink_param_request_read_message(1, 1, b"SERVO1_FUNCTION", -1)]

    s.run(setup, lambda tb: [(override([1800] * 8), GCS)])
    srv, st = s.srv, s.srv.autopilot.stats()
    acks = s.acks()
    interval_acks = [m.result for m in s.of("COMMAND_ACK") if m.command == APM.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert interval_acks == [APM.MAV_RESULT_ACCEPTED, APM.MAV_RESULT_ACCEPTED, APM.MAV_RESULT_DENIED]
    request_acks = [m.result for m in s.of("COMMAND_ACK") if m.command == APM.MAV_CMD_REQUEST_MESSAGE]
    assert request_acks == [APM.MAV_RESULT_ACCEPTED, APM.MAV_RESULT_FAILED]     # ATTITUDE yes, ODOMETRY no
    assert acks[APM.MAV_CMD_DO_SET_ACTUATOR] == APM.MAV_RESULT_UNSUPPORTED
    assert acks[APM.MAV_CMD_DO_SET_SERVO] == APM.MAV_RESULT_FAILED
    assert acks[APM.MAV_CMD_COMPONENT_ARM_DISARM] == APM.MAV_RESULT_ACCEPTED
    texts = s.texts()
    assert "No ap_message for mavlink id (331)" in texts
    assert "Requested rate for message ID 31 too fast. Increase SCHED_LOOP_RATE" in texts
    assert "ServoRelayEvent: Channel 1 is already in use" in texts
    assert st["intervals_us"]["31"] == 5000
    assert not s.of("ODOMETRY")
    # one ATTITUDE_QUATERNION per 100 Hz step at most; LOCAL_POSITION_NED only once the origin is set
    assert len(s.of("ATTITUDE_QUATERNION")) <= srv.k + 1
    lp = s.of("LOCAL_POSITION_NED")
    assert lp and min(m.time_boot_ms for m in lp) >= 500
    assert s.of("AHRS2") and s.of("SIMSTATE")                       # ArduPilot-only messages on the link
    hb = s.of("HEARTBEAT")
    assert {(m.type, m.autopilot, m.custom_mode) for m in hb} == {(12, 3, 19)}
    assert hb[-1].base_mode & APM.MAV_MODE_FLAG_SAFETY_ARMED
    values = {m.param_id: m.param_value for m in s.of("PARAM_VALUE")}
    assert values == {"MAV_GCS_SYSID": 255.0, "SERVO1_FUNCTION": 33.0}
    # the overrides were accepted but no output passes channels 9-16 through
    u = srv.rec_u[: srv.k]
    assert np.all(u == 1500) and np.all(srv.rec_f[: srv.k] == 0.0)
    assert st["overrides_accepted"] >= 90 and st["override_fields_ignored"] == 8 * st["overrides_accepted"]


def test_cli_serve_ardusub(procs):
    """`rt-sitl serve --autopilot ardusub` as a process: READY names the emulation, --passthrough sets
    SERVO1..8_FUNCTION = 59..66, --arm-after arms it, the GCS's overrides are accepted (DONE statistics)."""
    import json

    from procs import PY
    sitl = procs([PY, "-m", "sitl.cli", "serve", "--scenario", "bluerov2", "--url", "udpin:127.0.0.1:0",
                  "--duration", "1.0", "--autopilot", "ardusub", "--passthrough", "--origin-delay", "0.1",
                  "--arm-after", "0.5", "--no-sensor-errors", "--ready", "--connect-timeout", "20"])
    ready = sitl.wait_out("READY ", 30.0)
    assert ready is not None, sitl.err
    info = json.loads(ready)
    assert info["autopilot"] == "ardusub" and info["servo_functions"] == list(range(59, 67))
    port = int(info["local"].rsplit(":", 1)[1])
    c = Link(f"udpout:127.0.0.1:{port}", "gcs", GCS, 190)
    c.mav = APM.MAVLink(None, srcSystem=GCS, srcComponent=190)
    try:
        c.send(APM.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        c.send(interval(31, 10000))
        c.send(interval(32, 10000))
        t_end = time.monotonic() + 30.0
        done = None
        while done is None and time.monotonic() < t_end:
            for m in c.read():
                if m.get_type() == "LOCAL_POSITION_NED":
                    c.send(override([1600] * 8))
            done = sitl.wait_out("DONE ", 0.001)
    finally:
        c.close()
    assert done is not None, sitl.err
    ap = json.loads(done)["autopilot"]
    assert ap["armed"] and ap["origin_set"] and ap["overrides_accepted"] >= 50 and ap["overrides_refused"] == 0
