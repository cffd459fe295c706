import math

import numpy as np
import pytest

from allocation import effectiveness
from vehicle import dynamics as dyn
from vehicle.kinematics import (euler_rate_matrix, euler_to_quaternion, nu_from_eta_dot, eta_dot,
                                quaternion_to_euler, rotation, wrap_angle)
from vehicle.params import ConfigError, load_vehicle, perturb, vehicle_from_dict

S = 1 / math.sqrt(2)
RH, RV = 0.356, 0.252
TABLE = np.array([            # docs/vehicle.md, thruster geometry
    [S, -S, -S, S, 0, 0, 0, 0],
    [S, S, -S, -S, 0, 0, 0, 0],
    [0, 0, 0, 0, -1, -1, -1, -1],
    [0, 0, 0, 0, RV * S, RV * S, -RV * S, -RV * S],
    [0, 0, 0, 0, RV * S, -RV * S, -RV * S, RV * S],
    [RH, -RH, RH, -RH, 0, 0, 0, 0],
])


def test_effectiveness_from_geometry_matches_reference_table():
    p = load_vehicle()
    B = effectiveness(p.thrusters.positions, p.thrusters.directions)
    assert np.allclose(B, TABLE, atol=2e-3)   # the table's levers are rounded to 3 decimals


def test_rotation_is_orthonormal_and_matches_eq1():
    rng = np.random.default_rng(0)
    for _ in range(20):
        phi, th, psi = rng.uniform(-1, 1, 3)
        R = rotation(phi, th, psi)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        Rz = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
        Ry = np.array([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]])
        Rx = np.array([[1, 0, 0], [0, math.cos(phi), -math.sin(phi)], [0, math.sin(phi), math.cos(phi)]])
        assert np.allclose(R, Rz @ Ry @ Rx)


def test_euler_rate_matrix_eq2_by_finite_difference_of_rotation():
    # R_dot = R S(omega) with eta2_dot = T omega
    rng = np.random.default_rng(1)
    eta2 = rng.uniform(-0.5, 0.5, 3)
    w = rng.normal(size=3)
    h = 1e-6
    e2d = euler_rate_matrix(eta2[0], eta2[1]) @ w
    Rd = (rotation(*(eta2 + h * e2d)) - rotation(*(eta2 - h * e2d))) / (2 * h)
    R = rotation(*eta2)
    S = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    assert np.allclose(Rd, R @ S, atol=1e-6)


def test_quaternion_round_trip_and_wrap():
    rng = np.random.default_rng(2)
    for _ in range(50):
        e = (rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3))
        q = euler_to_quaternion(*e)
        assert math.isclose(sum(x * x for x in q), 1.0)
        assert np.allclose(rotation(*quaternion_to_euler(*q)), rotation(*e), atol=1e-9)
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_nu_eta_dot_inverse():
    eta = np.array([1, 2, 3, 0.1, -0.2, 0.7])
    nu = np.array([0.1, -0.2, 0.3, 0.01, 0.02, -0.03])
    assert np.allclose(nu_from_eta_dot(eta, eta_dot(eta, nu)), nu)


def test_mass_matrix_symmetric_positive_and_coriolis_skew():
    p = load_vehicle()
    M = dyn.mass_matrix(p)
    assert np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(M) > 0)
    rng = np.random.default_rng(3)
    for _ in range(10):
        nu = rng.normal(size=6)
        C = dyn.coriolis_rb(p, nu) + dyn.coriolis_added(dyn.added_mass(p), nu)
        assert np.allclose(C, -C.T)            # Fossen property: C skew-symmetric
        assert abs(nu @ C @ nu) < 1e-9         # Coriolis does no work


def test_fast_model_matches_matrix_forms():
    p = perturb(load_vehicle(), np.random.default_rng(4), 0.4)
    m = dyn.FastModel(p)
    rng = np.random.default_rng(5)
    for _ in range(30):
        eta = rng.uniform(-0.5, 0.5, 6)
        nu = rng.normal(scale=0.5, size=6)
        tau = rng.normal(scale=50, size=6)
        vc = rng.normal(scale=0.3, size=3)
        nu_c = np.concatenate((vc, np.zeros(3)))
        nu_r = nu - nu_c
        vcd = rng.normal(scale=0.1, size=3)
        rhs = (tau - dyn.coriolis_rb(p, nu) @ nu - dyn.coriolis_added(dyn.added_mass(p), nu_r) @ nu_r
               - dyn.damping(p, nu_r) @ nu_r - dyn.restoring(p, eta)
               + dyn.added_mass(p) @ np.concatenate((vcd, np.zeros(3))))
        want = np.linalg.solve(dyn.mass_matrix(p), rhs)
        assert np.allclose(m.nu_dot_fast(eta.tolist(), nu.tolist(), tau.tolist(), vc.tolist(), vcd.tolist()),
                           want, rtol=1e-10, atol=1e-10)
        assert np.allclose(m.nu_dot(eta, nu, tau, nu_c, np.concatenate((vcd, np.zeros(3)))), want)
        n_mat = (dyn.coriolis_rb(p, nu) + dyn.coriolis_added(dyn.added_mass(p), nu)) @ nu \
            + dyn.damping(p, nu) @ nu + dyn.restoring(p, eta)
        assert np.allclose(m.n_nominal(eta, nu), n_mat)


def test_restoring_neutral_vehicle_rights_itself():
    p = load_vehicle()
    g = dyn.restoring(p, np.array([0, 0, 0, 0.2, -0.1, 0]))
    assert g[3] > 0 and g[4] < 0           # moments oppose roll and pitch (CG below CB)
    assert abs(g[0]) < 1.0 and abs(g[2]) < 1.0   # W ~ B


def test_vehicle_file_errors_name_the_key(tmp_path):
    import tomllib
    from importlib import resources
    d = tomllib.loads(resources.files("vehicle").joinpath("data/odin.toml").read_text())
    d["rigid_body"]["mass_kg"] = -1
    with pytest.raises(ConfigError, match="rigid_body.mass_kg"):
        vehicle_from_dict(d, "x")
    d["rigid_body"]["mass_kg"] = 116.0
    d["damping"]["linear"] = [1, 2]
    with pytest.raises(ConfigError, match="damping.linear"):
        vehicle_from_dict(d, "x")
    with pytest.raises(ConfigError, match="nope.toml"):
        load_vehicle(tmp_path / "nope.toml")


def test_perturb_bounds_and_neutral_trim():
    p = load_vehicle()
    q = perturb(p, np.random.default_rng(7), 0.4)
    for name in ("inertia_cg", "added_linear", "damping_linear", "damping_quadratic"):
        r = getattr(q, name) / getattr(p, name)
        assert np.all((r >= 0.6 - 1e-12) & (r <= 1.4 + 1e-12))
    assert q.buoyancy == pytest.approx(q.mass * q.gravity)
    assert q.mass != p.mass
