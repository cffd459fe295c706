"""rt-sitl serve's sensor pipeline (`sitl.serve.SensorStreams`, issue 14): the scenario's bias, latency,
odometry rate, outages and split AHRS/DVL streams over MAVLink, on the in-process model's draws; the
lockstep refusal of a stream slower than the control rate; the split streams' messages as pymavlink
decodes them (fields, NaNs, time stamps, order), on a real UDP link on 127.0.0.1 with a socket standing
in for rtd (it answers each message rtd would tick on at once)."""
from __future__ import annotations

import dataclasses
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.environment import SensorModel
from sitl.pacing import StepStatus
from sitl.scenario import SensorSpec, load_scenario
from sitl.serve import DROPPED_SAMPLE, LOST_SAMPLE, SENT, SensorStreams, SitlServer, needs_streams
from vehicle.kinematics import euler_to_quaternion
from vehicle.params import ConfigError
from wire.fastlink import encode_actuator_controls
from wire.mavlink import M, MAV_COMP_ID_VIO, Link, new_mav

DT = 0.01
ROOT_SCENARIOS = Path(__file__).resolve().parents[2] / "sitl" / "scenarios"
ATT, ODO = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_ODOMETRY


def _drive(spec, steps=200, seed=3):
    """The in-process model and the pipeline side by side on one random state sequence: the samples each
    delivers, as (measurement time, values): odometry (12 values) and attitude (6)."""
    m = SensorModel(spec, np.random.default_rng(seed), DT)
    s = SensorStreams(spec, np.random.default_rng(seed), DT)
    rng = np.random.default_rng(9)
    o_in, o_sv, a_in, a_sv = [], [], [], []
    for k in range(steps):
        x = rng.normal(size=12)
        fresh, ts, e, n = m.measure(k * DT, x[:6], x[6:])
        odo, att = s.step(k, k * DT, x)
        if fresh:
            o_in.append((round(ts, 9), np.concatenate((e, n)).tolist()))
        if m.attitude is not None and m.attitude[0]:
            a_in.append((round(m.attitude[1], 9), np.concatenate((e[3:], n[3:])).tolist()))
        o_sv += [(round(ks * DT, 9), v) for kind, ks, v in odo if kind == SENT]
        a_sv += [(round(ks * DT, 9), v) for kind, ks, v in att if kind == SENT]
    return s, o_in, o_sv, a_in, a_sv


def test_the_pipeline_delivers_the_in_process_models_samples_on_its_draws():
    spec = SensorSpec(position_noise_m=0.01, attitude_noise_rad=0.002, velocity_noise_m_s=0.01,
                      rate_noise_rad_s=0.005, dropout_probability=0.1, position_bias_m=(0.02, -0.01, 0.0),
                      rate_bias_rad_s=(0.0, 0.0, 0.001), latency_s=0.05, odometry_rate_hz=10.0,
                      outages=((0.5, 0.8),))
    s, o_in, o_sv, _, _ = _drive(spec)
    assert len(o_sv) >= 12 and o_sv == o_in            # same times, same values (noise, bias) bit for bit
    assert s.dropped >= 1 and s.lost_in_outage == 3    # 0.5, 0.6, 0.7 lost; a drop-out drawn


def test_the_split_streams_deliver_the_in_process_models_attitude_and_dvl_samples():
    spec = SensorSpec(position_noise_m=0.01, attitude_noise_rad=0.002, rate_noise_rad_s=0.003,
                      attitude_bias_rad=(0.0, 0.0, 0.01), dropout_probability=0.1, latency_s=0.05,
                      odometry_rate_hz=5.0, attitude_rate_hz=100.0, outages=((0.5, 0.8),))
    s, o_in, o_sv, a_in, a_sv = _drive(spec)
    assert [t for t, _ in o_sv] == [t for t, _ in o_in] and len(o_sv) >= 5
    # the in-process model carries the DVL's position and velocity (its attitude part is the AHRS's)
    assert [v[:3] + v[6:9] for _, v in o_sv] == [v[:3] + v[6:9] for _, v in o_in]
    # it reports the AHRS only once both streams have delivered; from there on the samples are the same
    assert len(a_in) > 100 and [a for a in a_sv if a[0] >= a_in[0][0]] == a_in
    assert s.attitude_dropped >= 1 and s.attitude_samples == 200


def test_a_sample_is_delivered_latency_later_in_order_and_stamped_with_its_measurement_time():
    s = SensorStreams(SensorSpec(latency_s=0.033), np.random.default_rng(0), DT)
    got = []
    for k in range(30):
        odo, att = s.step(k, k * DT, np.full(12, float(k)))
        assert att == [] and len(odo) <= 1
        got += [(k, ks, v[0]) for _, ks, v in odo]
    # measured at k dt, sent at the first step at or after k dt + 33 ms: step k + 4; nothing before
    assert got[0] == (4, 0, 0.0) and [g[1] for g in got] == list(range(26))
    assert all(sent == ks + 4 and v == ks for sent, ks, v in got)


def test_odometry_and_attitude_rates_sample_on_their_own_grids():
    s = SensorStreams(SensorSpec(odometry_rate_hz=10.0, attitude_rate_hz=50.0), np.random.default_rng(0), DT)
    steps_o, steps_a = [], []
    for k in range(200):
        odo, att = s.step(k, k * DT, np.zeros(12))
        steps_o += [k for _ in odo]
        steps_a += [k for _ in att]
    assert steps_o == list(range(0, 200, 10)) and steps_a == list(range(0, 200, 2))
    assert s.samples == 20 and s.attitude_samples == 100


def test_an_outage_loses_the_samples_taken_in_it_and_says_so():
    s = SensorStreams(SensorSpec(odometry_rate_hz=10.0, outages=((0.3, 0.6),), latency_s=0.02),
                      np.random.default_rng(0), DT)
    kinds = {}
    for k in range(100):
        odo, _ = s.step(k, k * DT, np.zeros(12))
        for kind, ks, _ in odo:
            kinds[ks] = (kind, k)
    assert {ks for ks, (kind, _) in kinds.items() if kind == LOST_SAMPLE} == {30, 40, 50}
    assert all(kind == SENT for ks, (kind, _) in kinds.items() if ks not in (30, 40, 50))
    assert all(k == ks + 2 for ks, (_, k) in kinds.items())    # lost ones are marked when they would arrive
    assert s.lost_in_outage == 3 and DROPPED_SAMPLE not in {kind for kind, _ in kinds.values()}


def test_white_noise_and_drop_outs_alone_keep_the_default_path():
    assert not needs_streams(SensorSpec(position_noise_m=0.1, dropout_probability=0.2))
    for kw in ({"latency_s": 0.01}, {"odometry_rate_hz": 10.0}, {"attitude_rate_hz": 100.0},
               {"outages": ((1.0, 2.0),)}, {"velocity_bias_m_s": (0.0, 0.1, 0.0)}):
        assert needs_streams(SensorSpec(**kw)), kw


# ---- the step loop on a real UDP link -------------------------------------------------------------------------

class _FakeRtd:
    """A socket on 127.0.0.1 standing in for rtd: every frame the SITL writes is parsed by pymavlink and
    kept with the SITL's step; each message rtd would tick on (ODOMETRY; ATTITUDE_QUATERNION with split
    streams) is answered at once with a HIL_ACTUATOR_CONTROLS for its time."""

    def __init__(self, srv, split: bool):
        self.srv, self.split = srv, split
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        link = srv.link
        self.addr = ("127.0.0.1", int(link.local_address.rsplit(":", 1)[1]))
        link.client_timeout_s = 0.0
        link.clients[self.sock.getsockname()] = time.monotonic()
        self._write = link.write
        link.write = self.write
        self.mav = new_mav(1, 191)
        self.msgs = []                       # (step, message)

    def write(self, buf) -> bool:
        ok = self._write(buf)
        for m in self.mav.parse_buffer(bytes(buf)) or []:
            mid = m.get_msgId()
            if mid not in (ATT, ODO):
                continue
            self.msgs.append((self.srv.k, m))
            if mid == (ATT if self.split else ODO):
                t_us = m.time_boot_ms * 1000 if self.split else m.time_usec
                self.sock.sendto(encode_actuator_controls(0, 1, 191, t_us, [0.05] * self.srv.n_thr, 128, 1),
                                 self.addr)
        return ok

    def close(self):
        self.sock.close()
        self.srv.link.close()


def _serve(spec, duration_s=0.5, codec="lean", mode="lockstep"):
    sc = dataclasses.replace(load_scenario("paper").with_overrides(duration_s=duration_s), sensors=spec)
    link = Link("udpin:127.0.0.1:0", "sitl", 1, MAV_COMP_ID_VIO)
    srv = SitlServer(sc, link, mode, timeout_s=1.0, codec=codec)
    rtd = _FakeRtd(srv, spec.attitude_rate_hz > 0)
    try:
        srv._run_steps()
    finally:
        rtd.close()
    return srv, rtd.msgs


@pytest.mark.parametrize("codec", ("lean", "pymavlink"))
def test_split_streams_over_udp_as_pymavlink_decodes_them(codec):
    bias = (0.02, -0.01, 0.005)
    spec = SensorSpec(odometry_rate_hz=10.0, attitude_rate_hz=100.0, latency_s=0.03, position_bias_m=bias,
                      rate_bias_rad_s=(0.0, 0.0, 0.002))
    srv, msgs = _serve(spec, codec=codec)
    assert srv.k == 50 and srv.missing == 0 and srv.late == 0
    att = [(k, m) for k, m in msgs if m.get_msgId() == ATT]
    odo = [(k, m) for k, m in msgs if m.get_msgId() == ODO]
    # one ATTITUDE_QUATERNION a step from the first latency_s on (measured 3 steps before), every one answered
    assert [k for k, _ in att] == list(range(3, 50)) and srv.commands_rx == len(att)
    assert [m.time_boot_ms for _, m in att] == [10 * (k - 3) for k, _ in att]
    assert [k for k, _ in odo] == [3, 13, 23, 33, 43]                    # 10 Hz, 30 ms late
    assert [m.time_usec for _, m in odo] == [0, 100000, 200000, 300000, 400000]
    st = srv.rec_status[:50]
    assert np.all(st[:3] == StepStatus.IDLE) and np.all(st[3:] == StepStatus.OK)
    for k, m in odo:                         # position ODOMETRY: no attitude, no rates; the DVL's sample
        ks = k - 3
        x = srv.rec_x[ks]
        assert math.isnan(m.q[0]) and all(math.isnan(v) for v in (m.rollspeed, m.pitchspeed, m.yawspeed))
        np.testing.assert_allclose([m.x, m.y, m.z], x[:3] + np.array(bias), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose([m.vx, m.vy, m.vz], x[6:9], rtol=1e-6, atol=1e-6)
        assert m.frame_id == M.MAV_FRAME_LOCAL_NED and m.child_frame_id == M.MAV_FRAME_BODY_FRD
        # in its step it comes before the ATTITUDE_QUATERNION rtd ticks on
        i = msgs.index((k, m))
        assert msgs[i + 1][0] == k and msgs[i + 1][1].get_msgId() == ATT
        assert msgs[i + 1][1].time_boot_ms * 1000 == m.time_usec
    for k, m in att:                         # attitude stream: the body-to-NED quaternion and body rates
        x = srv.rec_x[k - 3]
        np.testing.assert_allclose([m.q1, m.q2, m.q3, m.q4], euler_to_quaternion(*x[3:6]), atol=1e-6)
        np.testing.assert_allclose([m.rollspeed, m.pitchspeed, m.yawspeed], x[9:] + [0.0, 0.0, 0.002],
                                   rtol=1e-6, atol=1e-6)
    st_ = srv.stats()["sensors"]
    assert st_["odometry_sent"] == 5 and st_["attitude_sent"] == 47 and st_["split"]


def test_one_stream_with_latency_and_an_outage_over_udp():
    spec = SensorSpec(latency_s=0.02, outages=((0.2, 0.25),))
    srv, msgs = _serve(spec, duration_s=0.4)
    odo = [(k, m.time_usec) for k, m in msgs]
    sent_steps = [k for k, _ in odo]
    assert all(m.get_msgId() == ODO for _, m in msgs)
    # measured at step j, sent at j + 2 stamped with j; j = 20..24 lost in the outage
    assert sent_steps == [j + 2 for j in range(38) if not 20 <= j < 25]
    assert all(t == round((k - 2) * 1e4) for k, t in odo)
    st = srv.rec_status[:40]
    assert st[:2].tolist() == [StepStatus.IDLE] * 2 and st[22:27].tolist() == [StepStatus.DROPPED] * 5
    assert srv.missing == 0 and srv.commands_rx == len(odo)
    assert srv.stats()["sensors"]["lost_in_outage"] == 5


def test_lockstep_refuses_a_stream_slower_than_the_control_rate_naming_the_way_out():
    sc = load_scenario("paper").with_overrides(duration_s=0.1)
    link = Link("udpin:127.0.0.1:0", "sitl", 1, MAV_COMP_ID_VIO)
    try:
        with pytest.raises(ConfigError, match=r"sensors\.odometry_rate_hz.*attitude_rate_hz >= 100.*realtime"):
            SitlServer(dataclasses.replace(sc, sensors=SensorSpec(odometry_rate_hz=10.0)), link, "lockstep")
        with pytest.raises(ConfigError, match=r"^sensors\.attitude_rate_hz: 50 Hz"):
            SitlServer(dataclasses.replace(sc, sensors=SensorSpec(odometry_rate_hz=10.0, attitude_rate_hz=50.0)),
                       link, "lockstep")
        # what lockstep can tick on: split streams with the AHRS at the control rate; and the wall clock any
        for spec, mode in ((SensorSpec(odometry_rate_hz=5.0, attitude_rate_hz=100.0), "lockstep"),
                           (SensorSpec(odometry_rate_hz=10.0), "realtime"),
                           (SensorSpec(odometry_rate_hz=200.0), "lockstep")):
            assert SitlServer(dataclasses.replace(sc, sensors=spec), link, mode).streams is not None
        # --no-sensor-errors: the table is ignored, nothing refused
        assert SitlServer(dataclasses.replace(sc, sensors=SensorSpec(odometry_rate_hz=10.0)), link, "lockstep",
                          sensor_errors=False).streams is None
    finally:
        link.close()


# ---- rt-sitl demo: rtd's configuration from the scenario ------------------------------------------------------

def test_the_demo_hands_rtd_the_scenarios_estimator_split_streams_and_a_freshness_of_its_rate(tmp_path):
    from daemon.config import config_from_dict
    from sitl.demo import daemon_config_for, freshness_timeout_for, toml_dumps
    from tracking.estimator import EstimatorSpec
    import tomllib

    sc = load_scenario(str(ROOT_SCENARIOS / "field-noise-ins.toml"))
    cfg = daemon_config_for(sc, str(ROOT_SCENARIOS / "field-noise-ins.toml"), "blf", 1, 2, tmp_path / "l.npz", False)
    assert cfg["estimator"] == dataclasses.asdict(sc.estimator) and cfg["estimator"]["enabled"]
    assert "odometry" not in cfg and cfg["safety"]["freshness_timeout_s"] == 0.2
    rtd = config_from_dict(tomllib.loads(toml_dumps(cfg)))       # rtd reads it back: the same estimator
    assert EstimatorSpec(**{k: getattr(rtd.estimator, k) for k in dataclasses.asdict(sc.estimator)}) == sc.estimator
    assert "estimator" not in daemon_config_for(load_scenario("paper"), "paper", "blf", 1, 2, tmp_path, False)
    # the AHRS/DVL scenario: split streams (rtd's odometry.streams), the timeout of the AHRS's rate
    ahrs = load_scenario(str(ROOT_SCENARIOS / "field-dvl-ahrs.toml"))
    cfg = daemon_config_for(ahrs, str(ROOT_SCENARIOS / "field-dvl-ahrs.toml"), "blf", 1, 2, tmp_path, False)
    assert cfg["odometry"] == {"streams": "split", "rate_hz": 5.0, "attitude_rate_hz": 100.0, "latency_s": 0.05} and cfg["estimator"]["enabled"]
    assert cfg["safety"]["freshness_timeout_s"] == 0.2
    off = daemon_config_for(ahrs, str(ROOT_SCENARIOS / "field-dvl-ahrs.toml"), "blf", 1, 2, tmp_path, False,
                            sensor_errors=False)            # --no-sensor-errors: one stream, every step
    assert "odometry" not in off and off["safety"]["freshness_timeout_s"] == 0.2
    # one slow stream with the estimator: its rate declared to rtd (the rate check, the outage rule)
    slow = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, odometry_rate_hz=10.0))
    cfg = daemon_config_for(slow, str(ROOT_SCENARIOS / "field-noise-ins.toml"), "blf", 1, 2, tmp_path / "l.npz", True)
    assert cfg["odometry"] == {"rate_hz": 10.0} and cfg["safety"]["freshness_timeout_s"] == pytest.approx(0.3)
    config_from_dict(tomllib.loads(toml_dumps(cfg)))                           # rtd accepts it
    # one stream on the wall clock: three sample intervals of its rate
    assert freshness_timeout_for(SensorSpec(odometry_rate_hz=10.0), 100.0) == pytest.approx(0.3)
    assert freshness_timeout_for(SensorSpec(odometry_rate_hz=5.0, latency_s=0.05), 50.0) == pytest.approx(0.6)
    assert freshness_timeout_for(SensorSpec(odometry_rate_hz=5.0, attitude_rate_hz=20.0), 50.0) == pytest.approx(0.2)
    assert freshness_timeout_for(SensorSpec(odometry_rate_hz=5.0, attitude_rate_hz=10.0), 50.0) == pytest.approx(0.3)
    assert EstimatorSpec() == load_scenario("paper").estimator


def test_the_demo_refuses_a_lockstep_it_cannot_tick_before_starting_anything(tmp_path):
    from sitl.demo import run_demo
    path = tmp_path / "slow.toml"
    path.write_text((ROOT_SCENARIOS / "paper.toml").read_text() + "\n[sensors]\nodometry_rate_hz = 10.0\n")
    with pytest.raises(ConfigError, match=r"sensors\.odometry_rate_hz.*--realtime"):
        run_demo(tmp_path / "out", str(path), duration=1.0, plot=False)
    assert not (tmp_path / "out").exists()


def test_the_emulated_ardusub_refuses_what_only_the_sensor_pipeline_applies():
    sc = load_scenario("bluerov2").with_overrides(duration_s=0.1)
    link = Link("udpin:127.0.0.1:0", "sitl", 1, MAV_COMP_ID_VIO)
    try:
        with pytest.raises(ConfigError, match=r"^sensors: .*--autopilot ardusub"):
            SitlServer(dataclasses.replace(sc, sensors=SensorSpec(latency_s=0.05)), link, "realtime",
                       autopilot={})
    finally:
        link.close()


def test_split_streams_on_the_wall_clock_send_each_sample_once():
    spec = SensorSpec(odometry_rate_hz=5.0, attitude_rate_hz=50.0)
    srv, msgs = _serve(spec, duration_s=0.6, mode="realtime")
    odo = [m.time_usec for _, m in msgs if m.get_msgId() == ODO]
    att = [m.time_boot_ms for _, m in msgs if m.get_msgId() == ATT]
    # 5 Hz DVL and 50 Hz AHRS on their grids (a step caught up after an overrun takes no sample)
    assert odo == sorted(set(odo)) and set(odo) <= {0, 200000, 400000} and len(odo) >= 2
    assert att == sorted(set(att)) and all(t % 20 == 0 for t in att) and len(att) >= 30 - srv.caught_up


def test_lockstep_split_streams_are_refused_above_1_khz_time_boot_ms_is_whole_ms():
    from sitl.serve import lockstep_refusal
    spec = SensorSpec(odometry_rate_hz=5.0, attitude_rate_hz=2000.0)
    assert lockstep_refusal(spec, 1000.0) is None                # 1 ms steps: distinct time_boot_ms
    why = lockstep_refusal(spec, 2000.0)
    assert why is not None and "time_boot_ms" in why and why.startswith("control_rate_hz: 2000 Hz")
    assert lockstep_refusal(SensorSpec(), 2000.0) is None        # one stream: time_usec, no such limit
