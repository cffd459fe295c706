"""The BlueROV2 scenario's boundaries follow the tuning rule of docs/control-law.md ("Tuning for a vehicle"),
and the closed loop they give tolerates the delay of a real link (in process, seconds)."""
from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from allocation import allocator_for
from analysis.summary import summarize
from sitl.demo import daemon_config_for, plausible_rate_limit
from sitl.scenario import load_scenario
from tracking.blf import alpha1_gain, yaw_gain
from tracking.laws import make_controller
from tracking.record import Log, row
from vehicle.dynamics import FastModel
from vehicle.params import load_vehicle

DELAY_PERIODS = 2          # the rule's allowance for the link: stream sample + override latency


def radial_gain(b: float, a: float) -> float:
    """k_r = -d(alpha_1 . z_hat)/d||z|| at the steady middle sphere s = m (a_dot = 0), from the law's own
    alpha1_gain (eq. (14)): alpha_1 radial = c(s) r, so k_r = -(c + 2 s dc/ds)."""
    m = 0.5 * (a + b)
    c, c_s, _, _ = alpha1_gain(m, a, 0.0, b)
    return -(c + 2.0 * m * c_s)


def yaw_rate_gain(e: float) -> float:
    """k_y = -d(psi_dot*)/d z_2 at z_2 = 0 (eq. (15), eps_dot = 0)."""
    g, _, _, _ = yaw_gain(0.0, e, 0.0)
    return -g


@pytest.fixture(scope="module")
def sc():
    return load_scenario("bluerov2")


def test_closed_forms_match_the_law():
    for a, b in ((0.25, 0.09), (0.16, 0.09), (0.49, 0.04)):
        assert radial_gain(b, a) == pytest.approx((a + b) * (a + b + 4.0) / (a - b) ** 2, rel=1e-9)
    for rho in (0.1, 0.2, 0.5):
        assert yaw_rate_gain(rho * rho) == pytest.approx(1.0 + 1.0 / (2.0 * rho * rho), rel=1e-9)


def test_scenario_boundaries_satisfy_the_rule(sc):
    bd, v = sc.boundaries, sc.vehicle
    T, h = v.thrusters.time_constant_s, sc.dt
    k_r = radial_gain(bd.eps_1b, bd.rho_inf1 ** 2)
    k_y = yaw_rate_gain(bd.rho_inf2 ** 2)
    # R1: the loop gains against the thruster lag plus the link delay
    assert k_r * (T + DELAY_PERIODS * h) <= 1.0
    assert k_y * (T + DELAY_PERIODS * h) <= 1.0
    # R2: the velocity error that saturates the weakest axis, against the reference speed plus the current
    fmax = max(v.thrusters.max_forward_n, v.thrusters.max_reverse_n)
    authority = np.abs(allocator_for(v.thrusters).B[:3]) @ np.full(v.thrusters.count, fmax)
    M1 = np.diag(FastModel(v).M1)
    v_sat = float(np.min(authority / (M1 * k_r)))
    v_ref = float(sc.reference_table["speed"])
    assert v_sat >= 1.5 * (v_ref + sc.current.mean_speed)
    # R3: the reference starts at the middle sphere of the initial shell (the minimum of V1 at t = 0)
    r_m0 = math.sqrt((bd.rho_01 ** 2 + bd.eps_1b) / 2.0)
    d0 = float(np.linalg.norm(sc.reference().sample(0.0).p - sc.eta0[:3]))
    assert d0 == pytest.approx(r_m0, abs=1e-3)
    assert math.sqrt(bd.eps_1b) < d0 < bd.rho_01
    # R4: the middle sphere's fastest shrink plus the reference speed, under half the top speed (0.97 m/s)
    rho_dot = bd.lambda_1 * (bd.rho_01 - bd.rho_inf1)
    assert v_ref + bd.rho_01 * rho_dot / (2.0 * r_m0) <= 0.5 * 0.97


def test_table_one_shape_fails_the_rule(sc):
    """The boundaries the scenario had (Table I's shape tightened to 0.4 m / 0.3 m): 15x too stiff."""
    k_r = radial_gain(0.09, 0.16)
    assert k_r == pytest.approx(217.0, abs=0.5)
    assert k_r * (sc.vehicle.thrusters.time_constant_s + DELAY_PERIODS * sc.dt) > 10.0


def _delayed_run(sc, duration_s: float, delay_ticks: int, boundaries=None):
    """The in-process loop with the command applied `delay_ticks` periods late (a link's delay)."""
    ctrl = make_controller("blf", sc.vehicle, sc.reference(), boundaries or sc.boundaries,
                           sc.controller_tables, period=sc.dt)
    plant = sc.make_plant()
    n = int(round(duration_s / sc.dt))
    rec = Log(sc.vehicle.thrusters.count, capacity=n)
    q = collections.deque([ctrl.neutral()] * delay_ticks)
    for k in range(n):
        out = ctrl.step(k * sc.dt, plant.eta, plant.nu)
        rec.append(row(out, plant.eta, plant.nu))
        q.append(out.command)
        plant.advance(q.popleft(), sc.dt)
    return summarize({c: rec.col(c) for c in rec.columns}, sc.dt)


def test_scenario_holds_both_funnels_with_link_delay(sc):
    s = _delayed_run(sc, 40.0, DELAY_PERIODS)
    print(f"\n[bluerov2, {DELAY_PERIODS} periods of delay] outside {s['dbcd_outside_s']} s, yaw {s['yaw_outside_s']} s, "
          f"thrust rms {s['thrust_rms_n']:.2f} N, tv {s['thrust_tv_n_per_s']:.1f} N/s, "
          f"saturated {s['saturated_fraction']:.3f}")
    assert s["dbcd_outside_s"] == 0.0 and s["yaw_outside_s"] == 0.0
    assert s["saturated_fraction"] == 0.0 and s["guard_ticks"] == 0


def test_old_boundaries_chatter_with_one_period_of_delay(sc, monkeypatch):
    """The same start and plant with the old boundaries (k_r = 217 1/s): the sampled-data check
    (tracking/rates.py) refuses them at 100 Hz; run anyway, once the shell has shrunk one control period of
    delay makes the thrusters chatter between their limits and the vehicle leaves."""
    import dataclasses

    from tracking import laws
    from vehicle.params import ConfigError
    old = dataclasses.replace(sc.boundaries, rho_01=1.5, rho_inf1=0.4, eps_1b=0.09, rho_inf2=0.15)
    with pytest.raises(ConfigError, match="below the minimum"):
        laws.check_rate(old, laws.gains_for("blf", sc.controller_tables.get("blf"), "controller.blf"), sc.dt)
    monkeypatch.setattr(laws, "check_rate", lambda *a, **kw: None)
    s = _delayed_run(sc, 40.0, 1, old)
    print(f"\n[old boundaries, 1 period of delay] outside {s['dbcd_outside_s']} s, saturated "
          f"{s['saturated_fraction']:.3f}, tv {s['thrust_tv_n_per_s']:.0f} N/s")
    assert s["saturated_fraction"] > 0.05 and s["dbcd_outside_s"] > 0.0


def test_plausible_rate_limit_above_the_plants_terminal_rates():
    v = load_vehicle("bluerov2_heavy")
    lim = plausible_rate_limit(v)
    B = np.asarray(allocator_for(v.thrusters).B)
    moment = np.abs(B[3:]) @ np.full(v.thrusters.count, v.thrusters.max_forward_n)
    terminal = np.sqrt(moment / np.asarray(v.damping_quadratic)[3:])
    assert lim >= 1.5 * terminal.max() - 0.05 and lim > 3.0
    cfg = daemon_config_for(load_scenario("bluerov2"), "bluerov2", "blf", 1, 2, None, True, autopilot="ardusub")
    assert cfg["safety"]["max_rate_rad_s"] == lim
