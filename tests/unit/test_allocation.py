"""Allocation on the ODIN-class vehicle (vehicle/data/odin.toml), checked against fixed vectors.

In the style of PX4's control_allocation tests: for a given wrench the expected thruster forces are
written out as literals, worked out by hand from the geometry (docs/vehicle.md) and not by re-running
the solver. The geometry makes the hand computation short:

- horizontal thrusters T1-T4 at 45 deg carry X, Y and N only; with s = 1/sqrt(2) and
  R_hor = 0.252 sqrt(2) = 0.35638 m their rows are X = s(1, -1, -1, 1), Y = s(1, 1, -1, -1),
  N = R_hor(1, -1, 1, -1): mutually orthogonal, so the minimum-norm solution is
  f_h = X^T Fx/2 + Y^T Fy/2 + N^T Nz/(4 R_hor^2);
- vertical thrusters T5-T8 push up (-z) and carry Z, K and M only: Z = -(1, 1, 1, 1),
  K = b(1, 1, -1, -1), M = b(1, -1, -1, 1), b = 0.178 m, so f_v = -Z^T Fz/4 + K^T Kx/(4b^2) + ...;
- the null space of B is spanned by (1, 1, 1, 1 | 0, 0, 0, 0) and (0, 0, 0, 0 | 1, -1, 1, -1): the
  centre of the +60/-45 N range (7.5 N) projects to 7.5 N on each horizontal thruster and 0 on the
  vertical ones (raising all vertical thrusters together is heave, not null space).
"""
import math

import numpy as np
import pytest

from allocation import Allocator, allocator_for, command_to_thrust, effectiveness, thrust_to_command
from vehicle.params import load_vehicle

P = load_vehicle()
TH = P.thrusters
TOL = 1e-9

S = 1.0 / math.sqrt(2.0)
R_HOR = 0.252 * math.sqrt(2.0)      # yaw lever of a horizontal thruster, m
B_VER = 0.178                       # roll/pitch lever of a vertical thruster, m

# The effectiveness matrix written out (docs/vehicle.md, "Thruster geometry"); rows X Y Z K M N.
B_TABLE = np.array([
    [S, -S, -S, S, 0, 0, 0, 0],
    [S, S, -S, -S, 0, 0, 0, 0],
    [0, 0, 0, 0, -1, -1, -1, -1],
    [0, 0, 0, 0, B_VER, B_VER, -B_VER, -B_VER],
    [0, 0, 0, 0, B_VER, -B_VER, -B_VER, B_VER],
    [R_HOR, -R_HOR, R_HOR, -R_HOR, 0, 0, 0, 0],
])


@pytest.fixture(scope="module")
def alloc():
    return allocator_for(TH)


def test_effectiveness_is_the_table(alloc):
    np.testing.assert_allclose(alloc.B, B_TABLE, atol=1e-12)


# ---- feasible wrenches: minimum-norm solution, exact ----------------------------------------------
# (name, wrench [X Y Z K M N], expected forces T1..T8 in N)
FEASIBLE = [
    # 100 N surge: 100/(2 sqrt 2) = 25 sqrt 2 on each horizontal thruster, signs of the X row
    # (T1, T4 push forward-ish, T2, T3 backward); vertical thrusters idle.
    ("surge", [100.0, 0, 0, 0, 0, 0],
     [35.35533905932737, -35.35533905932737, -35.35533905932737, 35.35533905932737, 0, 0, 0, 0]),
    # 80 N up (Z = -80 in FRD): 20 N on each vertical thruster, horizontal idle.
    ("heave", [0, 0, -80.0, 0, 0, 0],
     [0, 0, 0, 0, 20.0, 20.0, 20.0, 20.0]),
    # 10 N m yaw: 10/(4 R_hor) = 7.0149 N, alternating signs (T1, T3 turn clockwise seen from above).
    ("yaw", [0, 0, 0, 0, 0, 10.0],
     [7.014948226057019, -7.014948226057019, 7.014948226057019, -7.014948226057019, 0, 0, 0, 0]),
    # X 40, Y -20, up 30, roll +2, pitch -1, yaw +5:
    #   T1 = 10 s + 5/(4R), T2 = -30 s - 5/(4R), T3 = -10 s + 5/(4R), T4 = 30 s - 5/(4R);
    #   T5..T8 = 7.5 + (+-2 +-1)/(4b): port side (T5, T6, y < 0) up more for starboard-down roll,
    #   the bow pair (T5, T8) up less for nose-down pitch.
    ("combined", [40.0, -20.0, -30.0, 2.0, -1.0, 5.0],
     [10.578541924893983, -24.720677548624934, -3.563593698836965, 17.70572932256791,
      8.904494382022472, 11.713483146067416, 6.095505617977528, 3.286516853932584]),
]


@pytest.mark.parametrize("name,tau,expected", FEASIBLE, ids=[c[0] for c in FEASIBLE])
def test_feasible_wrench_gives_the_expected_forces(alloc, name, tau, expected):
    tau, expected = np.array(tau), np.array(expected)
    # the literal is a solution of B f = tau on the written-out table (independent of the code)...
    np.testing.assert_allclose(B_TABLE @ expected, tau, atol=TOL)
    r = alloc.allocate(tau)
    assert not r.saturated and r.group_scale == (1.0, 1.0)
    # ...and the allocator returns exactly it
    np.testing.assert_allclose(r.thrust, expected, atol=TOL)
    np.testing.assert_allclose(r.achieved, tau, atol=TOL)
    np.testing.assert_allclose(alloc.B @ r.thrust, tau, atol=TOL)


def test_feasible_solution_is_the_minimum_norm_one(alloc):
    # minimum norm <=> orthogonal to the null space of B (both null vectors written out)
    for _, tau, expected in FEASIBLE:
        f = alloc.allocate(np.array(tau)).thrust
        assert abs(f[:4].sum()) < TOL
        assert abs(f[4] - f[5] + f[6] - f[7]) < TOL


def test_feasible_wrenches_are_reproduced_exactly(alloc):
    rng = np.random.default_rng(0)
    n = 0
    for _ in range(200):
        tau = rng.normal(size=6) * np.array([30, 30, 30, 3, 3, 5])
        r = alloc.allocate(tau)
        if not r.saturated:
            n += 1
            assert np.allclose(r.achieved, tau, atol=1e-9)
            assert np.all(r.thrust <= TH.max_forward_n) and np.all(r.thrust >= -TH.max_reverse_n)
    assert n > 100


# ---- saturated wrenches: null-space centring, then priority groups --------------------------------

def test_surge_uses_the_asymmetric_range_through_the_null_space(alloc):
    # 200 N surge: minimum norm wants +-70.7 N, beyond both limits. Shifting all horizontal thrusters
    # by +7.5 N (null space) centres them in [-45, 60]; scaling then reaches +60 on T1, T4 and -45 on
    # T2, T3 at once: the whole range is used, 210 s = 148.49 N of surge. Plain scaling of the
    # minimum-norm solution would stop at 45/70.7 of 200 N = 127.28 N.
    r = alloc.allocate(np.array([200.0, 0, 0, 0, 0, 0]))
    assert r.saturated
    np.testing.assert_allclose(r.thrust, [60.0, -45.0, -45.0, 60.0, 0, 0, 0, 0], atol=TOL)
    np.testing.assert_allclose(r.achieved, [148.49242404917496, 0, 0, 0, 0, 0], atol=TOL)
    assert r.group_scale[0] == 1.0
    assert r.group_scale[1] == pytest.approx(0.742462120245875, abs=TOL)   # 52.5 / (50 sqrt 2)


def test_infeasible_heave_is_scaled_not_violated(alloc):
    # 1000 N up asks 250 N per vertical thruster: the heave group is scaled to 60/250 = 0.24, all four
    # at +60 N (240 N up). The horizontal thrusters sit at the null-space centre 7.5 N, which adds no
    # wrench; the empty surge/sway group keeps scale 1.
    r = alloc.allocate(np.array([0, 0, -1000.0, 0, 0, 0]))
    assert r.saturated
    np.testing.assert_allclose(r.thrust, [7.5, 7.5, 7.5, 7.5, 60.0, 60.0, 60.0, 60.0], atol=TOL)
    np.testing.assert_allclose(r.achieved, [0, 0, -240.0, 0, 0, 0], atol=TOL)
    assert r.group_scale == pytest.approx((0.24, 1.0), abs=TOL)


def test_yaw_is_served_before_surge(alloc):
    # 60 N m yaw + 100 N surge. Yaw first: 60/(4 R) = 42.09 N around the 7.5 N centre, feasible.
    # Surge then gets what T1 (+) and T2 (-) have left, both bind at once (symmetric room 10.41 N
    # against 35.36 N per unit scale): scale 0.29445, yaw in full.
    r = alloc.allocate(np.array([100.0, 0, 0, 0, 0, 60.0]))
    assert r.saturated
    np.testing.assert_allclose(
        r.thrust, [60.0, -45.0, 39.179378712684226, -24.179378712684226, 0, 0, 0, 0], atol=TOL)
    np.testing.assert_allclose(r.achieved, [29.44480500155594, 0, 0, 0, 0, 60.0], atol=TOL)
    assert r.group_scale == pytest.approx((1.0, 0.2944480500155594), abs=TOL)


def test_infeasible_yaw_leaves_nothing_for_surge(alloc):
    # 100 N m yaw exceeds the 4 R * 52.5 = 74.84 N m available: the yaw group scales to 0.7484 with
    # T1, T3 at +60 and T2, T4 at -45; no thruster has room left, so the surge group gets scale 0.
    r = alloc.allocate(np.array([100.0, 0, 0, 0, 0, 100.0]))
    assert r.saturated
    np.testing.assert_allclose(r.thrust, [60.0, -45.0, 60.0, -45.0, 0, 0, 0, 0], atol=TOL)
    np.testing.assert_allclose(r.achieved, [0, 0, 0, 0, 0, 74.84018172078419], atol=TOL)
    assert r.group_scale == pytest.approx((0.748401817207842, 0.0), abs=TOL)


def test_saturation_keeps_heave_and_yaw_scales_surge_sway(alloc):
    # X 400, Y 150, 100 N up, 25 N m yaw. Group 1 (heave 25 N per vertical thruster, yaw
    # 25/(4R) = 17.54 N) fits around the centre. Surge/sway then add 275 s, -125 s, -275 s, 125 s
    # per unit scale; T1 (pushed forward by surge, sway and yaw alike) binds first at +60:
    # scale = (60 - 7.5 - 17.54)/(275 s) = 0.17980, the others stay inside.
    tau = np.array([400.0, 150.0, -100.0, 0.0, 0.0, 25.0])
    r = alloc.allocate(tau)
    assert r.saturated
    np.testing.assert_allclose(
        r.thrust, [60.0, -25.92947485371412, -9.92525886971491, 5.854733723429026,
                   25.0, 25.0, 25.0, 25.0], atol=TOL)
    lam = 0.17979863535636437
    assert r.group_scale == pytest.approx((1.0, lam), abs=TOL)
    # heave and yaw in full, surge/sway shrunk along their own direction, no roll/pitch appears
    np.testing.assert_allclose(r.achieved, [lam * 400.0, lam * 150.0, -100.0, 0, 0, 25.0], atol=TOL)


def test_saturated_results_stay_inside_the_limits(alloc):
    rng = np.random.default_rng(1)
    for _ in range(200):
        tau = rng.normal(size=6) * np.array([200, 200, 200, 20, 20, 60])
        r = alloc.allocate(tau)
        assert np.all(r.thrust <= TH.max_forward_n + 1e-9) and np.all(r.thrust >= -TH.max_reverse_n - 1e-9)
        assert all(0.0 <= g <= 1.0 for g in r.group_scale)


# ---- thrust map and validation ---------------------------------------------------------------------

def test_thrust_command_round_trip_and_limits():
    f = np.linspace(-45, 60, 211)
    u = thrust_to_command(f, 60, 45)
    assert np.all(np.abs(u) <= 1)
    assert np.allclose(command_to_thrust(u, 60, 45), f)
    assert np.allclose(thrust_to_command(np.array([1e9, -1e9, np.nan, np.inf]), 60, 45), [1, -1, 0, 1])
    assert np.allclose(command_to_thrust(np.array([2.0, -2.0, np.nan]), 60, 45), [60, -45, 0])


def test_thrust_map_is_signed_square():
    # f = F u|u|: half command gives a quarter of the limit, on each side of the asymmetric range
    np.testing.assert_allclose(command_to_thrust(np.array([0.5, -0.5]), 60, 45), [15.0, -11.25], atol=TOL)
    np.testing.assert_allclose(thrust_to_command(np.array([15.0, -11.25]), 60, 45), [0.5, -0.5], atol=TOL)


def test_bad_limits_rejected():
    B = effectiveness(TH.positions, TH.directions)
    with pytest.raises(ValueError):
        Allocator(B, TH.upper, TH.lower)


# ---- a failed thruster: the availability mask -------------------------------------------------------
# With T1 dead the horizontal set T2, T3, T4 is square in (X, Y, N) (no null space left), so every
# horizontal wrench has exactly one solution; with T5 dead, T6-T8 are square in (Z, K, M).
DEAD = [
    # 40 N surge without T1: Y row s(f2 - f3 - f4) = 0 and N row R(-f2 + f3 - f4) = 0 give f4 = 0,
    # f3 = f2; the X row -2 s f2 = 40 gives f2 = f3 = -20 sqrt 2.
    ("surge, T1 dead", (0,), [40.0, 0, 0, 0, 0, 0],
     [0, -28.284271247461902, -28.284271247461902, 0, 0, 0, 0, 0]),
    # 10 N m yaw without T1: X and Y rows give f3 = 0, f4 = f2; N row -2 R f2 = 10: f2 = f4 = -5/R.
    ("yaw, T1 dead", (0,), [0, 0, 0, 0, 0, 10.0],
     [0, -14.029896452114038, 0, -14.029896452114038, 0, 0, 0, 0]),
    # 80 N up without T5: K row b(f6 - f7 - f8) = 0, M row b(-f6 - f7 + f8) = 0 give f7 = 0, f6 = f8;
    # Z row -(f6 + f7 + f8) = -80: f6 = f8 = 40.
    ("heave, T5 dead", (4,), [0, 0, -80.0, 0, 0, 0],
     [0, 0, 0, 0, 0, 40.0, 0, 40.0]),
]


@pytest.mark.parametrize("name,dead,tau,expected", DEAD, ids=[c[0] for c in DEAD])
def test_a_dead_thruster_is_dropped_and_the_rest_re_solve(alloc, name, dead, tau, expected):
    tau, expected = np.array(tau), np.array(expected)
    np.testing.assert_allclose(B_TABLE @ expected, tau, atol=TOL)
    on = np.ones(8, bool)
    on[list(dead)] = False
    a = alloc.with_available(on)
    r = a.allocate(tau)
    assert not r.saturated
    np.testing.assert_allclose(r.thrust, expected, atol=TOL)
    np.testing.assert_allclose(r.achieved, tau, atol=TOL)
    assert a.reachable() == (True,) * 6
    # the full set would have used the dead thruster
    assert np.any(np.abs(alloc.allocate(tau).thrust[list(dead)]) > 1.0)


def test_dead_thruster_saturated_surge():
    # 100 N surge without T1 asks f2 = f3 = -50 sqrt 2 = -70.7 N, beyond -45: no horizontal null space
    # is left (the centre shift is 0), the surge group scales to 45 / 70.71 = 0.63640 and delivers
    # 63.64 N with T2, T3 at -45 N; T1 stays at 0.
    on = np.ones(8, bool)
    on[0] = False
    a = allocator_for(TH, available=on)
    r = a.allocate(np.array([100.0, 0, 0, 0, 0, 0]))
    assert r.saturated
    np.testing.assert_allclose(r.thrust, [0, -45.0, -45.0, 0, 0, 0, 0, 0], atol=TOL)
    np.testing.assert_allclose(r.achieved, [63.63961030678928, 0, 0, 0, 0, 0], atol=TOL)
    assert r.group_scale == pytest.approx((1.0, 0.6363961030678928), abs=TOL)


def test_two_dead_horizontal_thrusters_lose_surge_and_yaw(alloc):
    # T3 (-s, -s, R) and T4 (s, -s, -R) alone: X alone needs f3 = f4 and f3 = -f4, so 0; yaw likewise;
    # sway -2 s f3 with f3 = f4 is still there, and the vertical set is untouched.
    on = np.ones(8, bool)
    on[[0, 1]] = False
    a = alloc.with_available(on)
    assert a.reachable() == (False, True, True, True, True, False)
    r = a.allocate(np.array([0, 20.0, 0, 0, 0, 0]))
    np.testing.assert_allclose(r.thrust, [0, 0, -10 * math.sqrt(2), -10 * math.sqrt(2), 0, 0, 0, 0], atol=TOL)
    # all back: the original solution
    back = a.with_available(np.ones(8, bool))
    np.testing.assert_allclose(back.B_pinv, alloc.B_pinv, atol=1e-15)
    np.testing.assert_allclose(back.centre_offset, alloc.centre_offset, atol=1e-15)


def test_mask_of_the_wrong_length_is_refused(alloc):
    with pytest.raises(ValueError, match="available"):
        alloc.with_available([True] * 7)
