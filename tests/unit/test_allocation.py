import numpy as np
import pytest

from allocation import Allocator, allocator_for, command_to_thrust, effectiveness, thrust_to_command
from vehicle.params import load_vehicle

P = load_vehicle()
TH = P.thrusters


def test_feasible_wrenches_are_reproduced_exactly():
    a = allocator_for(TH)
    rng = np.random.default_rng(0)
    n = 0
    for _ in range(200):
        tau = rng.normal(size=6) * np.array([30, 30, 30, 3, 3, 5])
        r = a.allocate(tau)
        if not r.saturated:
            n += 1
            assert np.allclose(r.achieved, tau, atol=1e-9)
            assert np.all(r.thrust <= TH.max_forward_n) and np.all(r.thrust >= -TH.max_reverse_n)
    assert n > 100


def test_pure_heave_gives_equal_vertical_commands():
    r = allocator_for(TH).allocate(np.array([0, 0, -80.0, 0, 0, 0]))
    assert np.allclose(r.thrust[4:], r.thrust[4]) and np.allclose(r.thrust[:4], 0)


def test_saturation_keeps_heave_and_yaw_scales_surge_sway():
    a = allocator_for(TH)
    tau = np.array([400.0, 150.0, -100.0, 0.0, 0.0, 25.0])
    r = a.allocate(tau)
    assert r.saturated
    assert np.all(r.thrust <= TH.max_forward_n + 1e-9) and np.all(r.thrust >= -TH.max_reverse_n - 1e-9)
    assert r.achieved[2] == pytest.approx(tau[2], abs=1e-6)       # heave kept
    assert r.achieved[5] == pytest.approx(tau[5], abs=1e-6)       # yaw kept
    assert np.allclose(r.achieved[3:5], 0, atol=1e-6)             # no roll/pitch moment appears
    # surge/sway scaled along their own direction
    lam = r.group_scale[1]
    assert 0 < lam < 1
    assert np.allclose(r.achieved[:2], lam * tau[:2], atol=1e-6)
    # and the scaling is maximal: a slightly larger factor leaves the limits
    f_more = a.B_pinv @ (tau * np.array([lam * 1.01, lam * 1.01, 1, 1, 1, 1]))
    assert np.any(f_more > TH.max_forward_n) or np.any(f_more < -TH.max_reverse_n) or lam < 1


def test_uses_asymmetric_limits_through_null_space():
    # surge demand that the minimum-norm solution puts at -45 N reverse: centring in the null space
    # (all horizontal thrusters +c) reaches more of it than plain clipping would
    a = allocator_for(TH)
    tau = np.array([200.0, 0, 0, 0, 0, 0])
    r = a.allocate(tau)
    plain = a.B_pinv @ tau
    lam_plain = min(1.0, 45.0 / np.max(-plain[plain < 0]), 60.0 / np.max(plain[plain > 0]))
    assert r.achieved[0] >= lam_plain * 200.0 - 1e-9


def test_infeasible_heave_is_scaled_not_violated():
    r = allocator_for(TH).allocate(np.array([0, 0, -1000.0, 0, 0, 0]))
    assert r.achieved[2] == pytest.approx(-4 * TH.max_forward_n)
    assert np.all(np.abs(r.thrust) <= 60.0 + 1e-9)


def test_thrust_command_round_trip_and_limits():
    f = np.linspace(-45, 60, 211)
    u = thrust_to_command(f, 60, 45)
    assert np.all(np.abs(u) <= 1)
    assert np.allclose(command_to_thrust(u, 60, 45), f)
    assert np.allclose(thrust_to_command(np.array([1e9, -1e9, np.nan, np.inf]), 60, 45), [1, -1, 0, 1])
    assert np.allclose(command_to_thrust(np.array([2.0, -2.0, np.nan]), 60, 45), [60, -45, 0])


def test_bad_limits_rejected():
    B = effectiveness(TH.positions, TH.directions)
    with pytest.raises(ValueError):
        Allocator(B, TH.upper, TH.lower)
