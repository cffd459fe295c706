"""Comparison laws A (eq. (34)) and B (eq. (35)), reconstructions: derivative and Lyapunov checks on the
reduced nominal model, sign decisions, adaptive-state handling, and short closed-loop runs."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tracking.comparison_a import CONTROLLED, ComparisonA, ComparisonAGains, rbf_centres, rbf_features
from tracking.comparison_b import (ComparisonB, ComparisonBGains, V_z1, V_z2, earth_frame_terms,
                                 grad_V_z1, grad_V_z2)
from tracking.controller import Boundaries
from tracking.laws import make_controller
from tracking.reference import PaperDubins
from vehicle.dynamics import Model
from vehicle.kinematics import eta_dot, euler_rate_matrix, rotation
from vehicle.params import ConfigError, load_vehicle

C = list(CONTROLLED)


@pytest.fixture(scope="module")
def model():
    return Model(load_vehicle("odin"))


@pytest.fixture(scope="module")
def ref():
    return PaperDubins()


def _random_state(rng, ref, t, pos_scale=1.5, yaw_scale=0.4, att=0.2, vel=0.6):
    r = ref.sample(t)
    eta = np.zeros(6)
    eta[:3] = r.p + rng.uniform(-pos_scale, pos_scale, 3)
    eta[3:5] = rng.uniform(-att, att, 2)
    eta[5] = r.psi + rng.uniform(-yaw_scale, yaw_scale)
    nu = np.concatenate((rng.uniform(-vel, vel, 3), rng.uniform(-0.4, 0.4, 3)))
    return eta, nu


def _times(rng, n):
    """Times away from the Dubins joins (the reference's velocity jumps)."""
    out = []
    while len(out) < n:
        t = rng.uniform(0.5, 199.5)
        if min(t % 20.0, 20.0 - t % 20.0) > 0.05:
            out.append(t)
    return out


# ---------------------------------------------------------------------------------------------------
# gains

def test_table_I_defaults():
    a = ComparisonAGains()
    assert (a.delta_a, a.delta_b, a.kappa, a.k_s) == (0.5, 0.1, 5.0, 5.0)
    assert a.K_d == (50.0, 50.0, 50.0, 30.0)
    assert a.K_p == (5000.0, 5000.0, 5000.0, 1500.0)
    b = ComparisonBGains()
    assert b.eps_1 == pytest.approx((math.sqrt(3) / 6,) * 3 + (0.1,))
    assert b.eps_2 == (0.3,) * 4 and (b.g1, b.g2, b.k) == (2.0, 5.0, 1.0)
    for G in (b.Gamma_0, b.Gamma_1, b.Gamma_2):
        assert G == pytest.approx((0.1, 0.1, 0.1, 0.01))
    assert b.Gamma_3 == pytest.approx((0.01, 0.01, 0.01, 0.001))
    # sign() unsmoothed by default, as printed
    assert a.sign_boundary_layer == 0.0 and b.sgn_boundary_layer == 0.0


@pytest.mark.parametrize("cls, kw, key", [
    (ComparisonAGains, {"K_d": (1.0, 2.0)}, "K_d"),
    (ComparisonAGains, {"K_p": (1.0, 2.0, 1.0, 1.0)}, "K_p"),
    (ComparisonAGains, {"rbf_layout": "hex"}, "rbf_layout"),
    (ComparisonAGains, {"inertia_feedforward_sign": 0.5}, "inertia_feedforward_sign"),
    (ComparisonBGains, {"eps_1": (0.1, 0.1, 0.1, 0.0)}, "eps_1"),
    (ComparisonBGains, {"sigma": 0.0}, "sigma"),
    (ComparisonBGains, {"theta_norm": "l1"}, "theta_norm"),
])
def test_validate_names_the_key(cls, kw, key):
    with pytest.raises(ValueError, match=f"^{key}: "):
        cls(**kw).validate()


def test_factory_builds_both_with_overrides(ref):
    p = load_vehicle("odin")
    a = make_controller("a", p, ref, Boundaries(), {"a": {"rbf_width": 0.5, "K_d": [1, 2, 3, 4]}})
    assert isinstance(a, ComparisonA) and a.name == "a" and a.gains.K_d == (1.0, 2.0, 3.0, 4.0)
    b = make_controller("b", p, ref, Boundaries(), {"b": {"sigma": 0.1}})
    assert isinstance(b, ComparisonB) and b.name == "b" and b.gains.sigma == 0.1
    with pytest.raises(ConfigError, match=r"controller\.b\.nope"):
        make_controller("b", p, ref, Boundaries(), {"b": {"nope": 1}})
    with pytest.raises(ConfigError, match=r"controller\.a\.K_p"):
        make_controller("a", p, ref, Boundaries(), {"a": {"K_p": [1, 2, 3, 4]}})


# ---------------------------------------------------------------------------------------------------
# Comparison A

def _reduced_flow_a(model, ctrl, t, eta, nu):
    """The reduced nominal model the reconstruction is designed on: exact kinematics (1)-(2),
    M_c nu_c_dot + n_c = tau_c, roll and pitch rates held (p_dot = q_dot = 0)."""
    r = ctrl.reference.sample(t)
    sig = ctrl.signals(t, eta, nu, r)
    wrench, _ = ctrl.wrench_from(sig, eta, nu)
    n = model.n_nominal(eta, nu)
    nu_dot = np.zeros(6)
    nu_dot[C] = np.linalg.solve(ctrl.M_c, wrench[C] - n[C])
    return eta_dot(eta, nu), nu_dot, sig


def _V_a(ctrl, t, eta, nu):
    return ctrl.signals(t, eta, nu, ctrl.reference.sample(t))["V"]


def _Vdot_a(model, ctrl, t, eta, nu, h=1e-6):
    ed, nd, sig = _reduced_flow_a(model, ctrl, t, eta, nu)
    vp = _V_a(ctrl, t + h, eta + h * ed, nu + h * nd)
    vm = _V_a(ctrl, t - h, eta - h * ed, nu - h * nd)
    return (vp - vm) / (2 * h), sig


def test_a_rbf_features():
    cen = rbf_centres((-1.0, 0.0, 1.0), 4, "diagonal")
    assert cen.shape == (3, 4) and np.all(cen[2] == 1.0)
    assert rbf_centres((-1.0, 0.0, 1.0), 4, "grid").shape == (81, 4)
    x = np.array([0.1, -0.2, 0.3, 0.0])
    phi = rbf_features(x, cen, 2.0)
    assert phi[1] == pytest.approx(math.exp(-float(x @ x) / 8.0))


def test_a_inertia_sign_decided_by_lyapunov(model, ref):
    """With W^T Phi = n_c exact (nominal model, no learning), `+M v_s_dot` gives
    V_dot = -v~' K_d v~ - k_s |v~|_1 - dxi' K_p dxi <= 0; the printed `-M v_s_dot` does not."""
    rng = np.random.default_rng(1)
    plus = ComparisonA(model, ref, Boundaries(), ComparisonAGains(use_nominal_model=True, rbf_gamma=0.0))
    minus = ComparisonA(model, ref, Boundaries(), ComparisonAGains(
        use_nominal_model=True, rbf_gamma=0.0, inertia_feedforward_sign=-1.0))
    Kd, Kp = plus.K_d, plus.K_p
    n_pos_minus = 0
    n_outside = 0
    for t in _times(rng, 60):
        eta, nu = _random_state(rng, ref, t)
        vd, sig = _Vdot_a(model, plus, t, eta, nu)
        vt = sig["v_t"]
        dxi = np.concatenate((sig["dxi_a"], [sig["dxi_b"]]))
        predicted = -vt @ (Kd * vt) - plus.gains.k_s * np.sum(np.abs(vt)) - dxi @ (Kp * dxi)
        assert vd == pytest.approx(predicted, rel=1e-5, abs=1e-6 * (1 + abs(predicted)))
        assert vd <= 0
        if sig["f_b1"] > 0 or sig["f_b2"] > 0:
            n_outside += 1
            assert vd < 0
    assert n_outside > 30
    # printed sign: V_dot = (the above) - 2 v~' M_c v_s_dot, indefinite: just outside the region and
    # moving outwards (v_s_dot large, the potential still small) V grows
    M = plus.M_c
    for t in _times(rng, 60):
        eta, nu = _random_state(rng, ref, t, yaw_scale=0.1, vel=1.0)
        u = rng.normal(size=3)
        eta[:3] = ref.sample(t).p + rng.uniform(0.5, 0.7) * u / np.linalg.norm(u)
        vd, sig = _Vdot_a(model, plus, t, eta, nu)
        vd_m, sig_m = _Vdot_a(model, minus, t, eta, nu)
        extra = -2.0 * sig["v_t"] @ M @ sig["v_s_dot"]
        assert vd_m == pytest.approx(vd + extra, rel=1e-5, abs=1e-6 * (1 + abs(vd) + abs(extra)))
        assert vd <= 0
        n_pos_minus += vd_m > 0
    assert n_pos_minus >= 5


def test_a_adaptation_integrates_tick_interval(model, ref):
    g = ComparisonAGains(rbf_gamma=20.0, rbf_sigma=0.01)
    ctrl = ComparisonA(model, ref, Boundaries(), g)
    rng = np.random.default_rng(2)
    eta, nu = _random_state(rng, ref, 5.0)
    ctrl.law(5.0, eta, nu, ref.sample(5.0))
    assert np.all(ctrl.W_hat == 0)                       # first call: nothing integrated
    W0 = ctrl.W_hat.copy()
    sig = ctrl.signals(5.03, eta, nu, ref.sample(5.03))
    ctrl.law(5.03, eta, nu, ref.sample(5.03))
    phi = rbf_features(sig["nu_c"], ctrl.centres, g.rbf_width)
    expect = (W0 - 20.0 * 0.03 * np.outer(phi, sig["v_t"])) / (1 + 20.0 * 0.03 * 0.01)
    np.testing.assert_allclose(ctrl.W_hat, expect, rtol=1e-12)
    ctrl.law(1000.0, eta, nu, ref.sample(199.0))         # a stall integrates at most adapt_max_dt_s
    assert np.all(np.isfinite(ctrl.W_hat))
    ctrl.reset()
    assert np.all(ctrl.W_hat == 0) and ctrl._t_adapt is None
    # anti-windup option: after a saturated tick the weights are held
    held = ComparisonA(model, ref, Boundaries(), dataclasses.replace(g, adapt_when_saturated=False))
    held.law(5.0, eta, nu, ref.sample(5.0))
    held._saturated = True
    held.law(5.03, eta, nu, ref.sample(5.03))
    assert np.all(held.W_hat == 0)


# ---------------------------------------------------------------------------------------------------
# Comparison B

def _fd_grad(f, z, h=1e-6):
    g = np.zeros_like(z)
    for i in range(len(z)):
        e = np.zeros_like(z)
        e[i] = h
        g[i] = (f(z + e) - f(z - e)) / (2 * h)
    return g


def test_b_gradient_claims():
    """(k P3 + P2) sgn_eps(z1) = dV_z1/dz1 and (k P2 + P1) sgn_eps(z2) = dV_z2/dz2 (finite differences)."""
    rng = np.random.default_rng(3)
    eps = np.array(ComparisonBGains().eps_1)
    eps2 = np.array(ComparisonBGains().eps_2)
    for k in (1.0, 0.3, 2.5):
        for _ in range(50):
            z = rng.uniform(-1.5, 1.5, 4)
            if np.any(np.abs(np.abs(z) - eps) < 1e-4) or np.any(np.abs(np.abs(z) - eps2) < 1e-4):
                continue
            np.testing.assert_allclose(grad_V_z1(z, eps, k), _fd_grad(lambda x: V_z1(x, eps, k), z),
                                       rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(grad_V_z2(z, eps2, k), _fd_grad(lambda x: V_z2(x, eps2, k), z),
                                       rtol=1e-6, atol=1e-9)
    # zero inside the regions
    assert np.all(grad_V_z1(0.5 * eps, eps, 1.0) == 0) and V_z1(0.5 * eps, eps, 1.0) == 0


def test_b_earth_frame_model(model):
    """M_eta eta_ddot + (C_eta + D_eta) eta_dot + g_eta = J^-T tau along the exact 6-DOF nominal model
    (J_dot by finite differences, independent of the T_dot in the code)."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        eta = np.concatenate((rng.uniform(-3, 3, 3), rng.uniform(-0.4, 0.4, 2), rng.uniform(-3, 3, 1)))
        nu = rng.uniform(-0.6, 0.6, 6)
        tau = rng.uniform(-50, 50, 6)
        nu_dot = model.M_inv @ (tau - model.n_nominal(eta, nu))
        h = 1e-6
        ed = eta_dot(eta, nu)
        etadd = (eta_dot(eta + h * ed, nu + h * nu_dot) - eta_dot(eta - h * ed, nu - h * nu_dot)) / (2 * h)
        M_eta, bias, J_inv = earth_frame_terms(model, eta, nu)
        np.testing.assert_allclose(M_eta @ etadd + bias, J_inv.T @ tau, rtol=1e-6, atol=1e-6)
        J = np.zeros((6, 6))
        J[:3, :3] = rotation(*eta[3:])
        J[3:, 3:] = euler_rate_matrix(eta[3], eta[4])
        np.testing.assert_allclose(J_inv @ J, np.eye(6), atol=1e-12)


def _alpha1(ctrl, t, eta, nu):
    return ctrl.signals(t, eta, nu, ctrl.reference.sample(t))["alpha1"]


def test_b_alpha1_dot(model, ref):
    """alpha_1_dot of the law = d/dt alpha_1 along the motion (away from the region edges)."""
    rng = np.random.default_rng(5)
    for layer in (0.0, 0.05):
        ctrl = ComparisonB(model, ref, Boundaries(), ComparisonBGains(sgn_boundary_layer=layer))
        checked = 0
        for t in _times(rng, 40):
            eta, nu = _random_state(rng, ref, t)
            sig = ctrl.signals(t, eta, nu, ref.sample(t))
            edge = np.abs(np.abs(sig["z1"]) - ctrl.eps1)
            if np.any(edge < 1e-3) or np.any(np.abs(edge - layer) < 1e-3):
                continue
            h = 1e-6
            ed = eta_dot(eta, nu)
            fd = (_alpha1(ctrl, t + h, eta + h * ed, nu) - _alpha1(ctrl, t - h, eta - h * ed, nu)) / (2 * h)
            np.testing.assert_allclose(sig["alpha1_dot"], fd, rtol=1e-5, atol=1e-6)
            checked += 1
        assert checked > 20


def _Vdot_b(model, ctrl, t, eta, nu):
    """V_dot = dV/dz1 z1_dot + dV/dz2 z2_dot on the reduced earth-frame nominal model under the law's
    body wrench (mapped back with J^-T, so the X, Y, Z, N mapping is checked too)."""
    r = ctrl.reference.sample(t)
    sig = ctrl.signals(t, eta, nu, r)
    wrench = ctrl.wrench_from(sig, eta)
    assert wrench[3] == 0 and wrench[4] == 0
    M_eta, bias, J_inv = earth_frame_terms(model, eta, nu)
    tau_eta = (J_inv.T @ wrench)[C]
    etac_dd = np.linalg.solve(M_eta[np.ix_(C, C)], tau_eta - bias[C])
    h = 1e-6
    ed = eta_dot(eta, nu)
    a1_dot = (_alpha1(ctrl, t + h, eta + h * ed, nu) - _alpha1(ctrl, t - h, eta - h * ed, nu)) / (2 * h)
    z1_dot = sig["z1_dot"]
    z2_dot = etac_dd - a1_dot
    return float(sig["G1"] @ z1_dot + sig["G2"] @ z2_dot), sig


def test_b_lyapunov_decreases_outside_regions(model, ref):
    rng = np.random.default_rng(6)
    g = ComparisonBGains()
    ctrl = ComparisonB(model, ref, Boundaries(), g)
    n_out = 0
    for t in _times(rng, 80):
        eta, nu = _random_state(rng, ref, t, pos_scale=0.8, yaw_scale=0.3, vel=0.8)
        sig = ctrl.signals(t, eta, nu, ref.sample(t))
        if np.any(np.abs(np.abs(sig["z1"]) - ctrl.eps1) < 1e-3):
            continue
        outside = np.any(sig["d1"] > 0) or np.any(sig["d2"] > 0)
        if not outside:
            continue
        n_out += 1
        for rho in (np.zeros((4, 4)), rng.uniform(0, 2, (4, 4))):
            ctrl.rho = rho
            vd, sig = _Vdot_b(model, ctrl, t, eta, nu)
            # the bound of the backstepping argument; it needs M_c^-1 nearly diagonal (small roll and
            # pitch): with |phi|, |theta| up to 0.5 rad and uneven rho_hat_3 it can fail (docs/comparisons.md)
            G1, d2 = sig["G1"], sig["d2"]
            bound = -g.g1 * G1 @ G1 - g.sigma * np.sum(np.abs(G1)) - g.g2 * d2 @ d2
            assert vd <= bound + 1e-6 * (1 + abs(bound))
            assert vd < 0
    ctrl.reset()
    assert np.all(ctrl.rho == 0)
    assert n_out > 40


def test_b_adaptation_integrates_tick_interval(model, ref):
    ctrl = ComparisonB(model, ref, Boundaries())
    rng = np.random.default_rng(7)
    eta, nu = _random_state(rng, ref, 30.0, pos_scale=1.0, vel=0.8)
    ctrl.law(30.0, eta, nu, ref.sample(30.0))
    assert np.all(ctrl.rho == 0)
    sig = ctrl.signals(30.01, eta, nu, ref.sample(30.01))
    rd = ctrl.rho_dot(sig)
    assert np.all(rd >= 0) and np.any(rd > 0)
    ctrl.law(30.01, eta, nu, ref.sample(30.01))
    np.testing.assert_allclose(ctrl.rho, 0.01 * rd, rtol=1e-12)
    ctrl.reset()
    assert np.all(ctrl.rho == 0) and ctrl._t_adapt is None
    held = ComparisonB(model, ref, Boundaries(), ComparisonBGains(adapt_when_saturated=False))
    held.law(30.0, eta, nu, ref.sample(30.0))
    held._saturated = True
    held.law(30.01, eta, nu, ref.sample(30.01))
    assert np.all(held.rho == 0)


# ---------------------------------------------------------------------------------------------------
# closed loop on the paper scenario (short)

@pytest.mark.parametrize("kind", ["a", "b"])
def test_paper_scenario_short_run(kind):
    from sitl.run import run_closed_loop
    from sitl.scenario import load_scenario

    sc = load_scenario("paper").with_overrides(duration_s=12.0)
    rec, summary = run_closed_loop(sc, kind)
    assert summary["controller"] == kind
    assert summary["nonfinite_ticks"] == 0
    for col in rec.columns:
        assert np.all(np.isfinite(rec.col(col))), col
    U = np.column_stack([rec.col(f"u{i + 1}") for i in range(8)])
    assert np.all(np.abs(U) <= 1.0)
    assert np.all(rec.col("tau_k") == 0) and np.all(rec.col("tau_m") == 0)
    assert np.all(np.isfinite(rec.col("V1"))) and np.all(rec.col("V1") >= 0)
    # on the nominal plant (no current, disturbance or model error) it closes in from 2.3 m; whether the
    # boundaries hold under the paper's conditions is the comparison's business, not a test's
    nominal = dataclasses.replace(
        sc, current=dataclasses.replace(sc.current, enabled=False),
        disturbance=dataclasses.replace(sc.disturbance, enabled=False),
        model_error=dataclasses.replace(sc.model_error, max_fraction=0.0))
    rec, summary = run_closed_loop(nominal, kind)
    d = rec.col("dist")
    assert summary["nonfinite_ticks"] == 0
    assert d[0] > 2.3 and np.max(d[-200:]) < 1.0


def test_reset_reproduces_run(model, ref):
    """reset() clears every adaptive state: the same ticks after a reset give the same wrenches."""
    rng = np.random.default_rng(8)
    states = [(0.01 * k, *_random_state(rng, ref, 0.01 * k)) for k in range(30)]
    for cls in (ComparisonA, ComparisonB):
        ctrl = cls(model, ref, Boundaries())
        first = [ctrl.step(t, e, n).wrench.copy() for t, e, n in states]
        ctrl.reset()
        second = [ctrl.step(t, e, n).wrench.copy() for t, e, n in states]
        np.testing.assert_array_equal(np.array(first), np.array(second))
