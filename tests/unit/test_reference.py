import math

import numpy as np
import pytest

from tracking.reference import PaperDubins, Waypoints, paper_eta_to_ned, reference_from_table
from vehicle.params import ConfigError


def _check_derivatives(ref, times, h=1e-5):
    for t in times:
        s0, sp, sm = ref.sample(t), ref.sample(t + h), ref.sample(t - h)
        if s0.segment != sp.segment or s0.segment != sm.segment:
            continue
        assert np.allclose((sp.p - sm.p) / (2 * h), s0.v, atol=1e-6)
        assert np.allclose((sp.v - sm.v) / (2 * h), s0.a, atol=1e-5)
        dpsi = math.remainder(sp.psi - sm.psi, 2 * math.pi)
        assert dpsi / (2 * h) == pytest.approx(s0.psi_dot, abs=1e-6)
        assert (sp.psi_dot - sm.psi_dot) / (2 * h) == pytest.approx(s0.psi_ddot, abs=1e-5)


def test_paper_dubins_matches_eq33_in_paper_frame():
    r = PaperDubins(to_ned=False)
    s = r.sample(50.0)      # middle of the first semicircle
    assert np.allclose(s.p, [math.sin(0.05 * math.pi * 10) + 4, -math.cos(0.05 * math.pi * 10) + 2, -2])
    assert s.psi == pytest.approx(0.5 * math.pi)
    assert np.allclose(r.sample(0.0).p, [0, 1, -2])
    assert np.allclose(r.sample(199.9).p, [0.2 * 19.9, 9, -2])


def test_paper_dubins_exact_derivatives_and_continuity():
    r = PaperDubins()
    _check_derivatives(r, np.linspace(0.5, 199.5, 400))
    # position continuous at every join; velocity jumps listed
    for tj in r.jumps:
        assert np.allclose(r.sample(tj - 1e-9).p, r.sample(tj).p, atol=1e-6)
    assert r.jumps == [20.0 * k for k in range(1, 10)]
    assert np.linalg.norm(r.sample(20.0).v - r.sample(19.999).v) == pytest.approx(0.2)


def test_paper_frame_mapping_is_a_proper_rotation():
    R = np.diag([1.0, -1.0, -1.0])
    assert np.isclose(np.linalg.det(R), 1.0)
    e = paper_eta_to_ned([1, -1, -1.4, 0.1, -0.1, 0.3])
    assert np.allclose(e, [1, 1, 1.4, 0.1, 0.1, -0.3])
    assert PaperDubins().sample(0).p[2] == pytest.approx(2.0)    # 2 m deep in NED


def test_waypoints_straight_and_arcs_constant_speed():
    pts = [[0, 0, 2], [10, 0, 2], [10, 10, 3], [0, 10, 3]]
    r = Waypoints(pts, speed=0.5, turn_radius=2.0)
    ts = np.linspace(0.1, r.duration - 0.1, 500)
    for t in ts:
        assert np.linalg.norm(r.sample(t).v) == pytest.approx(0.5)
    _check_derivatives(r, ts)
    end = r.sample(r.duration + 5)
    assert np.allclose(end.p, pts[-1]) and np.allclose(end.v, 0)
    # on the first arc the yaw rate is U/R
    arc_t = [t for t in ts if r.sample(t).segment == 1]
    assert arc_t and r.sample(arc_t[len(arc_t) // 2]).psi_dot == pytest.approx(0.5 / 2.0, rel=1e-3)


def test_waypoints_fixed_yaw_and_errors():
    r = Waypoints([[0, 0, 0], [1, 0, 0]], speed=1.0, turn_radius=0.0, yaw=0.3)
    assert r.sample(0.5).psi == 0.3
    with pytest.raises(ValueError):
        Waypoints([[0, 0, 0]], 1.0, 1.0)
    with pytest.raises(ValueError):
        Waypoints([[0, 0, 0], [1, 0, 0], [1, 1, 0]], 1.0, 5.0)   # radius too large for the legs


def test_reference_from_table_errors_name_key():
    with pytest.raises(ConfigError, match="reference.type"):
        reference_from_table({"type": "spiral"})
    with pytest.raises(ConfigError, match="reference.speed"):
        reference_from_table({"type": "waypoints", "points": [[0, 0, 0], [1, 0, 0]]})
    with pytest.raises(ConfigError, match="reference.bogus"):
        reference_from_table({"type": "paper_dubins", "bogus": 1})
