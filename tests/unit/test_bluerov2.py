"""The BlueROV2 Heavy-class vehicle files, the [thrusters.pwm] curve and its maps (allocation.thrust_map),
and the plant driven by servo PWM: still at neutral, moving as the ArduSub frame says for one thruster."""
from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources

import numpy as np
import pytest

from allocation import curve_limits, effectiveness, pwm_to_thrust, thrust_to_pwm
from sitl.environment import Current, CurrentSpec, Disturbance, DisturbanceSpec
from sitl.plant import Plant
from vehicle.params import BUILTIN_VEHICLES, ConfigError, PwmCurve, load_vehicle, vehicle_from_dict

SQ = PwmCurve()                                    # ArduSub SITL: 51.48 N out|out|, out = (pwm-1500)/400


def t200():
    return load_vehicle("bluerov2_heavy_t200").thrusters.pwm


# ---- the maps --------------------------------------------------------------------------------------------

def test_signed_square_is_ardusub_sitl_thrust():
    # SIM_Submarine: thrust = 51.48 * out * |out|, out = (pwm - 1500) / 400
    for pwm in (1100, 1300, 1474, 1526, 1700, 1900):
        out = (pwm - 1500) / 400
        assert pwm_to_thrust(pwm, SQ) == pytest.approx(51.48 * out * abs(out))


@pytest.mark.parametrize("curve", [SQ, "t200"])
def test_monotone_deadband_and_no_pulse(curve):
    c = t200() if curve == "t200" else curve
    p = np.arange(1000.0, 2001.0, 1.0)
    f = pwm_to_thrust(p, c)
    assert np.all(np.diff(f) >= 0)                                   # monotone
    dead = (p >= c.deadband_lo_us) & (p <= c.deadband_hi_us)
    assert np.all(f[dead] == 0) and np.all(f[~dead & (p > 1500)] > 0) and np.all(f[~dead & (p < 1500)] < 0)
    assert np.all(pwm_to_thrust([0, -5, np.nan], c) == 0)            # no pulse, no thrust
    assert pwm_to_thrust(2000, c) == pwm_to_thrust(c.range_hi_us, c)  # saturates beyond the range


@pytest.mark.parametrize("curve", [SQ, "t200"])
def test_inverse_outside_the_deadband(curve):
    c = t200() if curve == "t200" else curve
    p = np.concatenate((np.arange(c.range_lo_us, c.deadband_lo_us, 0.5), np.arange(c.deadband_hi_us + 0.5,
                                                                                    c.range_hi_us + 0.1, 0.5)))
    np.testing.assert_allclose(thrust_to_pwm(pwm_to_thrust(p, c), c), p, atol=1e-6)
    fwd, rev = curve_limits(c)
    f = np.linspace(-rev, fwd, 4001)
    f = f[np.abs(f) > 0.5]
    np.testing.assert_allclose(pwm_to_thrust(thrust_to_pwm(f, c), c), f, atol=1e-9)
    assert thrust_to_pwm(0.0, c) == c.neutral_us
    assert thrust_to_pwm(np.nan, c) == c.neutral_us
    assert thrust_to_pwm(1e6, c) == c.range_hi_us and thrust_to_pwm(-1e6, c) == c.range_lo_us


def test_thrust_below_the_deadband_edge_maps_to_neutral():
    f_edge = 51.48 * (25 / 400) ** 2                    # what 1525 us would give without the dead band
    assert thrust_to_pwm(0.9 * f_edge, SQ) == 1500
    assert thrust_to_pwm(1.1 * f_edge, SQ) > 1525


def test_t200_table_is_asymmetric():
    fwd, rev = curve_limits(t200())
    assert fwd == pytest.approx(51.44) and rev == pytest.approx(39.91)       # T200 16 V, 1900 / 1100 us
    assert thrust_to_pwm(-20.0, t200()) < 1500 - (thrust_to_pwm(20.0, t200()) - 1500)


# ---- the vehicle files -----------------------------------------------------------------------------------

def vehicle_dict(name="bluerov2_heavy") -> dict:
    return tomllib.loads(resources.files("vehicle").joinpath(f"data/{BUILTIN_VEHICLES[name]}").read_text())


@pytest.mark.parametrize("name", ["bluerov2_heavy", "bluerov2_heavy_t200"])
def test_vehicle_file_loads(name):
    v = load_vehicle(name)
    th = v.thrusters
    assert th.count == 8 and 10.0 <= v.mass <= 11.5
    assert v.buoyancy == pytest.approx(v.weight)                     # trimmed neutral
    assert th.pwm is not None
    B = effectiveness(th.positions, th.directions)
    assert np.linalg.matrix_rank(B) == 6                             # fully actuated (vectored 6-DOF)
    # ArduSub AP_Motors6DOF vectored_6dof factors (roll, pitch, yaw, throttle, forward, lateral): the signs of
    # the wrench of each motor (throttle -1 = +z force in SIM_Submarine)
    factors = [(0, 0, 1, 0, -1, 1), (0, 0, -1, 0, -1, -1), (0, 0, -1, 0, 1, 1), (0, 0, 1, 0, 1, -1),
               (1, -1, 0, -1, 0, 0), (-1, -1, 0, -1, 0, 0), (1, 1, 0, -1, 0, 0), (-1, 1, 0, -1, 0, 0)]
    for i, (r, p, y, t, fw, lat) in enumerate(factors):
        col = B[:, i]
        assert np.sign(col[0]) == fw and np.sign(col[1]) == lat and np.sign(col[2]) == -t
        assert np.sign(col[5]) == y
        if t:                                                        # vertical thrusters: roll and pitch
            assert np.sign(col[3]) == r and np.sign(col[4]) == p


def test_builtin_names_work_where_odin_does():
    from sitl.scenario import scenario_from_dict
    sc = scenario_from_dict({"vehicle": "bluerov2_heavy", "initial": {"eta": [0.0] * 6},
                             "reference": {"type": "paper_dubins"}})
    assert sc.vehicle.name == "bluerov2-heavy"


@pytest.mark.parametrize("key,value,needle", [
    ("law", "cubic", "thrusters.pwm.law"),
    ("deadband_us", [1530, 1540], "thrusters.pwm"),
    ("range_us", [1100], "thrusters.pwm.range_us"),
    ("points", [[1100, -1.0], [1500, 0.0], [1900, 1.0], [1800, 2.0]], "thrusters.pwm.points"),
    ("bogus", 1, "thrusters.pwm.bogus"),
])
def test_pwm_table_errors_name_the_key(key, value, needle):
    d = vehicle_dict()
    d["thrusters"]["pwm"][key] = value
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        vehicle_from_dict(d, "v.toml")


def test_limits_beyond_the_curve_are_refused():
    d = vehicle_dict()
    d["thrusters"]["max_forward_n"] = 60.0
    with pytest.raises(ConfigError, match=r"thrusters\.max_forward_n"):
        vehicle_from_dict(d, "v.toml")


# ---- the plant on PWM ------------------------------------------------------------------------------------

def plant(eta0=(0.0, 0.0, 2.0, 0.0, 0.0, 0.0)):
    v = load_vehicle("bluerov2_heavy")
    rng = np.random.default_rng(0)
    return Plant(v, eta0, np.zeros(6), Current(CurrentSpec(enabled=False), rng),
                 Disturbance(DisturbanceSpec(enabled=False), rng))


def run(p: Plant, pwm, seconds: float, dt: float = 0.01):
    for _ in range(int(round(seconds / dt))):
        p.advance_thrust(p.pwm_thrust(pwm), dt)


def test_still_at_neutral_pwm():
    p = plant()
    run(p, [1500] * 8, 10.0)
    np.testing.assert_allclose(p.eta, [0, 0, 2, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(p.nu, 0, atol=1e-9)
    q = plant()
    run(q, [0] * 8, 1.0)                                            # no pulse: no thrust either
    np.testing.assert_allclose(q.eta, [0, 0, 2, 0, 0, 0], atol=1e-9)


def test_one_vertical_thruster_rolls_and_pitches_as_the_frame_says():
    """Motor 5 (front-right vertical) alone at 1700 us for 3 s: roll +, nose down, the vehicle sinks
    (ArduSub SITL, measured: roll -0.06 -> +0.91 rad in 3 s)."""
    p = plant()
    pwm = [1500] * 8
    pwm[4] = 1700
    run(p, pwm, 3.0)
    assert p.thrust[4] == pytest.approx(51.48 * 0.25, rel=1e-3)
    roll, pitch = p.eta[3], p.eta[4]
    assert 0.3 < roll < 1.5 and pitch < -0.1
    assert p.eta[2] > 2.0


def test_one_horizontal_thruster_pushes_aft_starboard_and_yaws():
    """Motor 1 (forward -1, lateral +1, yaw +1 in AP_Motors6DOF) alone at 1700 us."""
    p = plant()
    pwm = [1500] * 8
    pwm[0] = 1700
    run(p, pwm, 0.3)
    u, v, r = p.nu[0], p.nu[1], p.nu[5]
    assert u < -0.01 and v > 0.01 and r > 0.1


def test_pwm_drive_needs_a_curve():
    p = Plant(load_vehicle("odin"), np.zeros(6), np.zeros(6),
              Current(CurrentSpec(enabled=False), np.random.default_rng(0)),
              Disturbance(DisturbanceSpec(enabled=False), np.random.default_rng(0)))
    with pytest.raises(ValueError, match="pwm"):
        p.pwm_thrust([1500] * 8)


def test_demo_writes_the_agreed_ardupilot_keys():
    """rt-sitl demo --autopilot ardusub: rtd's config has exactly the keys agreed with the daemon side, the
    scenario's waypoints relative to the start pose as an armed_pose reference."""
    from sitl.demo import daemon_config_for
    from sitl.scenario import load_scenario
    from pathlib import Path
    sc = load_scenario("bluerov2")
    cfg = daemon_config_for(sc, "bluerov2", "blf", 14560, 14551, Path("log.npz"), True, autopilot="ardusub")
    assert cfg["vehicle"] == "bluerov2_heavy" and cfg["output"] == "rc_override"
    assert cfg["odometry"] == {"source": "ardupilot"}
    assert cfg["rc_override"] == {"channels": list(range(9, 17)), "system_id": 255}
    assert cfg["loop"]["clock"] == "wall"
    ref = cfg["reference"]
    assert ref["frame"] == "armed_pose"
    p0 = np.asarray(sc.reference_table["points"], float) - sc.eta0[:3]
    np.testing.assert_allclose(ref["points"], p0)
    assert daemon_config_for(sc, "bluerov2", "blf", 1, 2, Path("l"), True)["output"] == "mavlink"


def test_pwm_curve_table_round_trips():
    from vehicle.params import load_vehicle, pwm_curve_from_dict, pwm_curve_to_table
    for name in ("bluerov2_heavy", "bluerov2_heavy_t200"):
        c = load_vehicle(name).thrusters.pwm
        assert pwm_curve_from_dict(pwm_curve_to_table(c), "t") == c
