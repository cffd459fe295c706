"""rtd on split streams (odometry.streams = "split"): ATTITUDE_QUATERNION (attitude + rates, the tick's
stream) and ODOMETRY with q[0] = NaN (position + body velocity), judged per part; and the position-variance
outage rule (estimator.max_position_uncertainty_m) on split and joined streams. docs/daemon.md, *Split
streams*, *Position outage*. Fake messages through pymavlink, real loopback sockets, a fake clock."""
from __future__ import annotations

import math

import numpy as np
import pytest

from daemon.config import config_from_dict
from daemon.main import check_report
from daemon.odometry_input import OdometryInput, PositionOutage, SplitOdometryInput
from daemon.safety import Mode
from tracking.estimator import (EstimatorSpec, PositionCovariance, outage_allowance, position_sigma3, shell_margin,
                                steady_state)
from vehicle.kinematics import euler_to_quaternion
from vehicle.params import ConfigError
from wire.mavlink import NAN21, M
from wire.odometry import (AttitudeSample, OdometryLimits, check_attitude_part, check_odometry, check_position_part,
                           odometry_state_f, reason_key)
from wire.telemetry import Fault

from test_daemon_unit import CaptureOutput, FakeClock, base_config, build_daemon, odo, quiet_config, wire, with_key

ETA = (1.0, -2.0, 2.5, 0.1, -0.2, 2.9)
NU = (0.2, -0.1, 0.05, 0.01, -0.02, 0.3)
NAN = math.nan


def aq(t_ms, eta=ETA, nu=NU, q=None):
    """An ATTITUDE_QUATERNION as received (pymavlink round trip)."""
    q = euler_to_quaternion(eta[3], eta[4], eta[5]) if q is None else q
    return wire(M.MAVLink_attitude_quaternion_message(int(t_ms), *[float(c) for c in q], *[float(v) for v in nu[3:]]))


def pos(t_us, eta=ETA, nu=NU, frame_id=1, quality=0, q0=NAN):
    """A position-stream ODOMETRY: q[0] = NaN, rates NaN."""
    return wire(M.MAVLink_odometry_message(int(t_us), frame_id, 12, *[float(v) for v in eta[:3]], [q0, 0.0, 0.0, 0.0],
                                           *[float(v) for v in nu[:3]], NAN, NAN, NAN, NAN21, NAN21, 0,
                                           M.MAV_ESTIMATOR_TYPE_NAIVE, quality))


# ---- the part checks (wire.odometry) -----------------------------------------------------------------------

LIM = OdometryLimits()


def test_part_checks_judge_their_parts_with_the_odometry_reasons():
    a = AttitudeSample(aq(20))
    assert a.time_usec == 20000 and a.reset_counter == 0 and a.get_msgId() == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    assert check_attitude_part(a, None, None, LIM) is None
    assert check_position_part(pos(20000), None, None, LIM) is None       # NaN q and rates are not its parts
    assert reason_key(check_odometry(pos(20000), None, None, LIM)) == "nonfinite"   # a whole ODOMETRY it is not
    bad_att = {"nonfinite": aq(20, nu=(0, 0, 0, NAN, 0, 0)), "quaternion": aq(20, q=(0.9, 0.0, 0.0, 0.0)),
               "limits": aq(20, nu=(0, 0, 0, 4.0, 0, 0))}
    for key, m in bad_att.items():
        assert reason_key(check_attitude_part(AttitudeSample(m), None, None, LIM)) == key
    bad_pos = {"nonfinite": pos(1, eta=(NAN, 0, 0, 0, 0, 0)), "frame": pos(1, frame_id=7),
               "quality": pos(1, quality=-1), "limits": pos(1, nu=(4.0, 0, 0, 0, 0, 0))}
    for key, m in bad_pos.items():
        assert reason_key(check_position_part(m, None, None, LIM)) == key
    assert reason_key(check_position_part(pos(1, eta=(2e4, 0, 0, 0, 0, 0)), None, None, LIM)) == "limits"
    # time: strictly increasing, by at most the jump, per stream
    assert reason_key(check_attitude_part(a, 20000, 0, LIM)) == "time"
    assert reason_key(check_position_part(pos(30000), 10000, 0, LIM, 15000)) == "time"
    assert check_position_part(pos(30000), 20000, 0, LIM, 15000) is None
    sys_lim = OdometryLimits(system_id=9)
    assert reason_key(check_attitude_part(a, None, None, sys_lim)) == "system"


# ---- the split input (daemon.odometry_input.SplitOdometryInput) ---------------------------------------------

def split_cfg(**over):
    d = quiet_config()
    d = with_key(d, "loop.rate_hz", 50.0)
    d = with_key(d, "odometry.streams", "split")
    d = with_key(d, "odometry.rate_hz", 5.0)
    d = with_key(d, "estimator.enabled", True)
    for k, v in over.items():
        d = with_key(d, k.replace("__", "."), v)
    return config_from_dict(d)


def test_split_input_joins_the_parts_and_judges_each_stream():
    cfg = split_cfg()
    od = OdometryInput.from_config(cfg)
    assert isinstance(od, SplitOdometryInput) and od.tick_msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    assert od.fault(0.0).code == Fault.ODOM_MISSING and "ATTITUDE_QUATERNION" in od.fault(0.0).text
    assert od.on_message(aq(20), 0.0) == (True, False) and od.last_is_tick
    f = od.fault(0.001)
    assert f.code == Fault.ODOM_MISSING and "position" in f.text and od.last is None
    assert od.on_message(pos(20000), 0.001) == (True, False) and not od.last_is_tick
    assert od.fault(0.002) is None
    eta, nu = od.state_f()
    want_eta, want_nu = odometry_state_f(odo(20000, np.array(ETA), np.array(NU)))
    assert eta == pytest.approx(want_eta, abs=1e-6) and nu == pytest.approx(want_nu, abs=1e-6)
    # an insane position sample is the position's fault; the attitude stream is unaffected
    assert od.on_message(pos(40000, eta=(NAN, 0, 0, 0, 0, 0)), 0.02) == (False, True)
    assert od.on_message(aq(40), 0.02) == (True, False)
    f = od.fault(0.021)
    assert f.code == Fault.ODOM_INSANE and f.text == "position rejected: nonfinite"
    # the attitude stream is stale after the freshness timeout, the position stream is not judged by it
    assert od.on_message(pos(60000), 0.04) == (True, False)
    assert od.fault(0.041) is None
    od.on_message(aq(60), 0.04)
    f = od.fault(0.04 + cfg.safety.freshness_timeout_s + 0.01)
    assert f.code == Fault.ODOM_STALE and f.text.startswith("attitude stale")
    for k in range(1, 20):                        # attitude keeps coming, position does not: still fresh
        od.on_message(aq(60 + 20 * k), 0.04 + 0.02 * k)
    assert od.fault(0.04 + 0.02 * 19 + 0.001) is None      # 0.38 s without position, under the allowance
    c = od.counters()
    assert c["streams"]["attitude_rx"] == 22 and c["streams"]["position_rx"] == 2 and c["rejected"]["nonfinite"] == 1


def test_lockstep_position_gap_longer_than_the_time_jump_is_accepted():
    """Lockstep: a position sample after a gap longer than safety.max_time_jump_s is taken (the attitude
    stream's time went on meanwhile), not rejected as a jump."""
    od = OdometryInput.from_config(split_cfg(safety__max_time_jump_s=0.5))
    od.on_message(pos(0), 0.0)
    od.on_message(aq(0), 0.0)
    for k in range(1, 101):                       # 2 s of attitude, no position
        od.on_message(aq(20 * k), 0.0)
    assert od.on_message(pos(2_000_000), 0.0) == (True, False)
    assert od.on_message(pos(4_100_000), 0.0)[0] is False          # ahead of the attitude's time by > 0.5 s


# ---- the daemon on split streams (lockstep) -----------------------------------------------------------------

def split_daemon(**over):
    cfg = split_cfg(**{"arming__auto_arm": True, "arming__arm_healthy_s": 0.0, "safety__recovery_s": 0.1, **over})
    clock = FakeClock()
    cap = CaptureOutput()
    return build_daemon(cfg, clock, [cap]), clock, cap


def step(dm, clock, k, with_position: bool):
    """One 50 Hz lockstep step: the position ODOMETRY if due, then the ATTITUDE_QUATERNION (a tick)."""
    clock.t += 0.001
    if with_position:
        dm.on_odometry(pos(20000 * k), clock(), tick=True)
    dm.on_odometry(aq(20 * k), clock(), tick=True)


def spy_samples(dm) -> list:
    """Record each (t, fresh, t_s, attitude) the loop hands the estimating controller's step_sample."""
    calls = []
    real = dm.ctrl.step_sample

    def spy(t, fresh, t_s, eta, nu, attitude=None):
        calls.append((t, fresh, t_s, attitude))
        return real(t, fresh, t_s, eta, nu, attitude)

    dm.ctrl.step_sample = spy
    return calls


def test_lockstep_ticks_on_the_attitude_and_feeds_each_part_at_its_time():
    dm, clock, cap = split_daemon()
    calls = spy_samples(dm)
    try:
        for k in range(50):
            n = len(cap.sent)
            clock.t += 0.001
            if k % 10 == 0:
                dm.on_odometry(pos(20000 * k), clock(), tick=True)
                assert len(cap.sent) == n                 # a position sample is no tick
            dm.on_odometry(aq(20 * k), clock(), tick=True)
            assert len(cap.sent) == n + 1 and cap.sent[-1][1] == 20000 * k     # answered with its time
        assert dm.safety.mode == Mode.ACTIVE and calls
        for t, fresh, t_s, (fresh_a, t_a) in calls:
            k = round(t / 0.02)
            assert fresh_a and t_a == t                   # every tick brings an attitude sample, at its time
            assert fresh == (k % 10 == 0)                 # a position sample only when one came
            assert t_s == pytest.approx(0.02 * (k - k % 10))   # the position's own time
    finally:
        dm.close()



def test_a_reset_restarts_the_estimator_from_the_newest_position_at_its_own_time():
    """After a fail-safe recovery (law and estimator reset) the estimator starts again from the newest
    position sample at its own time, even when it came before the last law tick: not from an older position
    stamped with the attitude's time (0.1 m off at 0.5 m/s and 5 Hz, beyond the shell's margin)."""
    dm, clock, cap = split_daemon(safety__recovery_s=0.04)
    calls = []
    real = dm.ctrl.step_sample

    def spy(t, fresh, t_s, eta, nu, attitude=None):
        calls.append((t, fresh, t_s, attitude, dm.ctrl.estimator.started))
        return real(t, fresh, t_s, eta, nu, attitude)

    dm.ctrl.step_sample = spy
    try:
        k = 0
        for _ in range(101):                      # position samples at k % 10 == 0, the last at k = 100
            step(dm, clock, k, k % 10 == 0)
            k += 1
        assert dm.safety.mode == Mode.ACTIVE
        clock.t += 0.001
        dm.on_odometry(aq(20 * k, nu=(0, 0, 0, NAN, 0, 0)), clock(), tick=True)     # an insane attitude: a fault
        k += 1
        assert dm.safety.mode == Mode.FAILSAFE
        n = len(calls)
        while dm.safety.mode != Mode.ACTIVE and k < 109:
            step(dm, clock, k, False)
            k += 1
        assert dm.safety.mode == Mode.ACTIVE and len(calls) == n + 1
        t, fresh, t_s, (fresh_a, t_a), started = calls[-1]
        assert not started and fresh and t_s == pytest.approx(2.0) and t_a == pytest.approx(t) and t > 2.05
        assert dm.ctrl.estimator.started
    finally:
        dm.close()

# ---- the outage rule ---------------------------------------------------------------------------------------

def converged(spec, rate_hz, n=200):
    c = PositionCovariance(spec)
    for i in range(n):
        c.sample(i / rate_hz)
    return c


def test_outage_rule_trips_after_the_computed_allowance_not_before_and_clears():
    spec = EstimatorSpec(enabled=True)
    limit = shell_margin(0.5, 0.09)
    allow = outage_allowance(spec, 5.0, limit)
    assert 3.0 < allow < 3.6                  # the INS figures at 5 Hz carry a 3 s DVL outage (docs)
    o = PositionOutage(spec, limit)
    o.cov = converged(spec, 5.0)
    P, _ = steady_state(0.2, spec.acceleration_noise_m_s2 ** 2, spec.disturbance_rate_m_s3 ** 2,
                        spec.position_noise_m ** 2, spec.velocity_noise_m_s ** 2)
    assert o.cov.P == pytest.approx(P, rel=1e-6)          # the recursion is the estimator's steady state
    for age in np.linspace(0.0, allow - 1e-3, 40):
        assert o.fault(age) is None, age
    f = o.fault(allow + 1e-3)
    assert f is not None and f.code == Fault.ODOM_STALE and o.lost and o.losses == 1
    assert f"limit {limit:.4f} m" in f.text and "position lost: uncertainty" in f.text
    assert o.fault(allow + 1.0) is not None and o.losses == 1          # one loss, not one per tick
    o.sample(o.cov.t + allow + 1.0)                                    # a sample returns
    assert o.fault(0.0) is None and not o.lost



def test_declared_latency_counts_in_the_outage_age():
    """A sample arrives odometry.latency_s after it was measured, and the law's estimate is carried that
    much past its time: the rule judges 3 sqrt(P_00) at age + latency, so it trips that much sooner after
    the last arrival, and the allowances at config load (and the refusal) are that much shorter."""
    spec = EstimatorSpec(enabled=True)
    limit = shell_margin(0.5, 0.09)
    allow = outage_allowance(spec, 5.0, limit)
    o = PositionOutage(spec, limit, latency_s=0.05)
    o.cov = converged(spec, 5.0)
    assert o.fault(allow - 0.05 - 1e-3) is None
    assert o.fault(allow - 0.05 + 1e-3) is not None and o.lost
    ident = {"odometry__latency_s": 0.05, "estimator__effectiveness_time_s": 20.0}
    cfg = split_cfg(**ident)
    w = cfg.position_warn_m
    assert cfg.outage_allowance_s(w) == pytest.approx(outage_allowance(cfg.estimator, 5.0, w) - 0.05, abs=1e-9)
    assert OdometryInput.from_config(cfg).outage.latency == 0.05
    noisy = {"estimator__acceleration_noise_m_s2": 0.18, "estimator__disturbance_rate_m_s3": 0.01}
    assert 0.4 < split_cfg(estimator__effectiveness_time_s=20.0, **noisy).outage_allowance_s(w) < 0.45
    with pytest.raises(ConfigError, match=r"^estimator: .* arrives \(odometry\.latency_s = 0\.05 s after its "
                                          r"measurement\), less than two sample intervals"):
        split_cfg(**ident, **noisy)

def test_outage_allowance_is_the_first_crossing_of_the_limit():
    spec = EstimatorSpec(enabled=True, acceleration_noise_m_s2=0.01)
    qa, qd = spec.acceleration_noise_m_s2 ** 2, spec.disturbance_rate_m_s3 ** 2
    P, _ = steady_state(0.1, qa, qd, spec.position_noise_m ** 2, spec.velocity_noise_m_s ** 2)
    T = outage_allowance(spec, 10.0, 0.05)
    assert position_sigma3(P, T, qa, qd) == pytest.approx(0.05, rel=1e-6)
    assert all(position_sigma3(P, t, qa, qd) <= 0.05 for t in np.linspace(0, T, 50))
    assert outage_allowance(spec, 10.0, 1e-4) == 0.0                # below the steady state itself


def test_daemon_split_stays_active_through_a_short_gap_and_failsafes_on_a_long_one():
    dm, clock, cap = split_daemon()
    vl = dm.links.vehicle
    allow = dm.cfg.outage_allowance_s()
    try:
        k = 0
        for _ in range(600):                     # 12 s at 50 Hz, position at 5 Hz: steady (P converges in ~10 s)
            step(dm, clock, k, k % 10 == 0)
            k += 1
        assert dm.safety.mode == Mode.ACTIVE
        for _ in range(50):                      # a 1 s gap: the estimate carries it
            step(dm, clock, k, False)
            k += 1
        assert dm.safety.mode == Mode.ACTIVE and dm.safety.failsafe_count == 0
        for _ in range(600):                     # steady again
            step(dm, clock, k, k % 10 == 0)
            k += 1
        while k % 10:
            step(dm, clock, k, False)
            k += 1
        step(dm, clock, k, True)                 # the last position sample before the long gap
        k += 1
        gap_start = k - 1
        warn_allow = dm.cfg.outage_allowance_s(dm.cfg.position_warn_m)
        k_warn = None
        while dm.safety.mode == Mode.ACTIVE and k < gap_start + 600:
            step(dm, clock, k, False)
            if k_warn is None and dm.odom.outage.uncertain:
                k_warn = k                       # above the shell's margin: a warning, the law flies on
                assert dm.safety.mode == Mode.ACTIVE and cap.sent[-1][0].any()
                dm.periodic()                    # the warning's STATUSTEXT goes out with the upkeep
            k += 1
        gap = (k - 1 - gap_start) * 0.02
        assert k_warn is not None and warn_allow < allow
        assert warn_allow - 0.02 <= (k_warn - gap_start) * 0.02 <= warn_allow + 0.04, (k_warn, warn_allow)
        assert any("position uncertain" in t and "guarantee not assured" in t for _, t in vl.statustexts())
        assert dm.safety.mode == Mode.FAILSAFE and dm.safety.tripped.code == Fault.ODOM_STALE
        assert allow - 0.02 <= gap <= allow + 0.04, (gap, allow)    # not before the allowance, within a tick
        assert not cap.sent[-1][0].any()
        texts = [t for _, t in vl.statustexts() if "FAILSAFE" in t]
        assert texts and "position lost: uncertainty" in texts[-1] and "limit 0.5000 m" in texts[-1]
        for _ in range(20):                       # samples return: recovered after recovery_s
            step(dm, clock, k, k % 10 == 0)
            k += 1
        assert dm.safety.mode == Mode.ACTIVE and not dm.odom.outage.uncertain
        c = dm.counters()
        assert c["position_lost"] == 1 and c["position_limit_m"] == pytest.approx(0.5)
        assert c["position_uncertain"] == 1 and c["position_warn_m"] == pytest.approx(0.0877, abs=1e-4)
    finally:
        dm.close()


def test_joined_stream_with_the_estimator_applies_the_rule_wall_clock():
    """joined + [estimator]: the rule judges the one stream's position too; freshness_timeout_s still
    bounds the whole message (it carries the attitude)."""
    d = base_config()
    for k, v in {"links.vehicle": "udpin:127.0.0.1:0", "links.gcs": "", "loop.clock": "wall", "loop.rate_hz": 50.0,
                 "odometry.rate_hz": 5.0, "estimator.enabled": True, "estimator.max_position_uncertainty_m": 0.03,
                 "safety.freshness_timeout_s": 5.0}.items():
        d = with_key(d, k, v)
    cfg = config_from_dict(d)
    od = OdometryInput.from_config(cfg)
    assert not isinstance(od, SplitOdometryInput) and od.outage is not None
    allow = cfg.outage_allowance_s()
    assert 0.4 < allow < 5.0
    for i in range(3000):
        assert od.on_message(odo(200000 * i), 0.2 * i)[0]
    t_last = 0.2 * 2999
    assert od.fault(t_last + allow - 0.01) is None
    f = od.fault(t_last + allow + 0.01)
    assert f.code == Fault.ODOM_STALE and f.text.startswith("position lost")
    assert od.fault(t_last + 5.01).text.startswith("odometry stale")     # the message's own freshness
    # estimator off: the joined input is today's (no rule, no new counters)
    plain = OdometryInput.from_config(config_from_dict(with_key(with_key(d, "estimator.enabled", False),
                                                                "odometry.rate_hz", 0.0)))
    assert plain.outage is None and "position_lost" not in plain.counters()


# ---- configuration ----------------------------------------------------------------------------------------

def test_config_errors_name_the_keys():
    with pytest.raises(ConfigError, match=r"^odometry\.streams: .*estimator\.enabled"):
        split_cfg(estimator__enabled=False)
    with pytest.raises(ConfigError, match=r"^odometry\.rate_hz: required with odometry\.streams = \"split\""):
        split_cfg(odometry__rate_hz=0.0)
    with pytest.raises(ConfigError, match=r"^odometry\.streams: expected one of joined, split"):
        split_cfg(odometry__streams="both")
    with pytest.raises(ConfigError, match=r"^estimator: its figures let .*pass 0\.0877 m \(the final shell's margin\)"
                                          r".*less than two sample intervals.*odometry\.rate_hz"):
        split_cfg(estimator__acceleration_noise_m_s2=1.0, estimator__disturbance_rate_m_s3=1.0)   # field-dvl figures
    with pytest.raises(ConfigError, match=r"^estimator\.max_position_uncertainty_m: must be >= 0"):
        split_cfg(estimator__max_position_uncertainty_m=-0.1)
    cfg = split_cfg(estimator__max_position_uncertainty_m=0.05)
    assert cfg.position_limit_m == 0.05
    assert split_cfg().position_limit_m == 0.5                              # 0: the final outer radius
    assert split_cfg().position_warn_m == pytest.approx(shell_margin(0.5, 0.09))
    assert cfg.position_warn_m == 0.05                  # a lost level below the margin: the warning is at it too



def test_split_attitude_rate_is_the_attitude_stream_not_the_dvl():
    """On split streams the yaw check judges the ATTITUDE_QUATERNION stream (0 = loop.rate_hz), not the DVL's
    rate: a 2 Hz DVL (above the translational minimum, 1.09 Hz with Table I) is not refused for the yaw margin
    (3.99 Hz); a declared slow AHRS is, and one stream at 2 Hz still is, naming its key."""
    cfg = split_cfg(odometry__rate_hz=2.0)
    assert cfg.odometry.rate_hz == 2.0 and cfg.odometry.attitude_rate_hz == 0.0
    with pytest.raises(ConfigError, match=r"^odometry\.attitude_rate_hz: 2 Hz is below the minimum 3\.99 Hz"):
        split_cfg(odometry__rate_hz=5.0, odometry__attitude_rate_hz=2.0)
    d = with_key(with_key(with_key(base_config(), "estimator.enabled", True), "links.gcs", ""), "odometry.rate_hz", 2.0)
    with pytest.raises(ConfigError, match=r"^odometry\.rate_hz \(attitude with the position samples\): 2 Hz"):
        config_from_dict(d)

def test_check_prints_the_outage_allowance():
    cfg = split_cfg()
    lines = "\n".join(check_report(cfg))
    assert "split streams" in lines and (f"allows {cfg.outage_allowance_s(cfg.position_warn_m):.2f} s and "
                                         f"{cfg.outage_allowance_s():.2f} s without a position sample") in lines
    assert "guarantee not assured" in lines and "lost (fail-safe) above 0.500 m" in lines
    assert "from the steady state at 5 Hz (odometry.rate_hz)" in lines
    d = with_key(with_key(base_config(), "estimator.enabled", True), "links.gcs", "")
    joined = "\n".join(check_report(config_from_dict(d)))
    assert "assumed loop.rate_hz" in joined and "joined stream: a message older than" in joined
    assert "position outage" not in "\n".join(check_report(config_from_dict(base_config())))


def test_wall_clock_takes_the_newest_sample_of_each_stream_at_its_age():
    cfg = split_cfg(loop__clock="wall", arming__auto_arm=True, arming__arm_healthy_s=0.0)
    clock = FakeClock()
    dm = build_daemon(cfg, clock, [CaptureOutput()])
    calls = spy_samples(dm)
    try:
        t0 = clock.t
        dm.on_odometry(pos(0), clock())                  # no tick on the wall clock: stored
        clock.t += 0.05
        dm.on_odometry(aq(50), clock())
        clock.t += 0.01
        dm.tick_wall(clock())                            # arms
        for k in range(1, 6):                            # 50 Hz attitude, no new position
            clock.t += 0.02
            dm.on_odometry(aq(50 + 20 * k), clock() - 0.004)     # received 4 ms before the tick
            dm.tick_wall(clock())
        assert dm.safety.mode == Mode.ACTIVE and len(calls) >= 5
        t, fresh, t_s, (fresh_a, t_a) = calls[-1]
        assert fresh_a and not fresh
        assert t - t_a == pytest.approx(0.004, abs=1e-9)                   # each at its own age
        assert t - t_s == pytest.approx(clock() - t0, abs=1e-9)
        assert not dm.odom.stale(clock()) and dm.odom.stale(clock() + cfg.safety.freshness_timeout_s + 0.01)
    finally:
        dm.close()


def test_declared_latency_places_each_sample_that_much_earlier():
    """odometry.latency_s with the estimator: in lockstep the tick's time is the sample's measurement time,
    so the law's now is latency later (the plant's time) with the samples at their own times; on the wall
    clock each sample is its age plus the latency old (docs/daemon.md, *Split streams*)."""
    lat = 0.04
    dm, clock, cap = split_daemon(odometry__latency_s=lat, estimator__effectiveness_time_s=20.0)
    calls = spy_samples(dm)
    try:
        for k in range(20):
            step(dm, clock, k, k % 10 == 0)
        assert dm.safety.mode == Mode.ACTIVE and calls
        for t, fresh, t_s, (fresh_a, t_a) in calls:
            k = round((t - lat) / 0.02)
            assert t_a == pytest.approx(0.02 * k) and t - t_a == pytest.approx(lat)   # attitude: latency old
            assert t_s == pytest.approx(0.02 * (k - k % 10))                           # position: its own time
    finally:
        dm.close()
    # wall clock, joined stream: age + latency
    cfg = split_cfg(loop__clock="wall", arming__auto_arm=True, arming__arm_healthy_s=0.0,
                    odometry__streams="joined", odometry__latency_s=lat, estimator__effectiveness_time_s=20.0)
    clock = FakeClock()
    dm = build_daemon(cfg, clock, [CaptureOutput()])
    calls = spy_samples(dm)
    try:
        for k in range(5):
            clock.t += 0.02
            dm.on_odometry(odo(20000 * k), clock() - 0.004)      # received 4 ms before the tick
            dm.tick_wall(clock())
        assert calls
        t, fresh, t_s, _ = calls[-1]
        assert fresh and t - t_s == pytest.approx(0.004 + lat, abs=1e-9)
    finally:
        dm.close()
