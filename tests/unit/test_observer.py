import math

import numpy as np

from tracking.observer import SuperTwistingObserver


def _run(obs, d_fun, T=40.0, h=0.01, explicit=False):
    """Scalar-per-axis plant v_dot = f + d(t) with a known f; returns times, d, d_hat."""
    v = np.zeros(3)
    f = np.array([0.1, -0.2, 0.05])
    obs.update(v, f, 0.0)
    ts, ds, dh = [], [], []
    vh = v.copy()
    dhat = np.zeros(3)
    k1, k2, k3, k4 = obs.k
    for k in range(int(T / h)):
        t = k * h
        # exact integration of v over [t, t+h] for d = c + A sin(w t) handled by fine sub-steps
        for j in range(10):
            tt = t + j * h / 10
            v = v + h / 10 * (f + d_fun(tt))
        if explicit:      # explicit Euler of (18), for comparison
            e = v - vh
            vh = vh + h * (f + dhat + k1 * np.sqrt(np.abs(e)) * np.sign(e) + k2 * e)
            dhat = dhat + h * (k3 * np.sign(e) + k4 * e)
            cur = dhat.copy()
        else:
            cur = obs.update(v, f, h).copy()
        ts.append(t + h)
        ds.append(d_fun(t + h))
        dh.append(cur)
    return np.array(ts), np.array(ds), np.array(dh)


def test_observer_converges_to_a_known_disturbance():
    obs = SuperTwistingObserver(3, 0.3, 2.1, 1.1, 1.21)      # Table I gains
    d = lambda t: np.array([0.2, -0.1 + 0.05 * math.sin(0.2 * t), 0.05 * math.cos(0.1 * t)])
    ts, ds, dh = _run(obs, d)
    late = ts > 20
    assert np.max(np.abs(dh[late] - ds[late])) < 0.01          # m/s^2, from 0.2 initial error
    early = ts < 0.5
    assert np.max(np.abs(dh[early] - ds[early])) > 0.05       # it really had to converge


def test_implicit_discretisation_does_not_chatter():
    """Around the sliding set the explicit Euler step of sign() flips d_hat every tick; the implicit
    step settles on it. Measure the total variation of d_hat in steady state (constant d)."""
    d = lambda t: np.array([0.1, 0.1, 0.1])
    gains = (0.3, 2.1, 1.1, 1.21)
    ts, ds, dh_imp = _run(SuperTwistingObserver(3, *gains), d)
    _, _, dh_exp = _run(SuperTwistingObserver(3, *gains), d, explicit=True)
    late = ts > 20
    tv_imp = np.sum(np.abs(np.diff(dh_imp[late], axis=0)))
    tv_exp = np.sum(np.abs(np.diff(dh_exp[late], axis=0)))
    assert tv_imp < 1e-6
    assert tv_exp > 100 * max(tv_imp, 1e-9)


def test_implicit_step_solves_its_equation():
    obs = SuperTwistingObserver(1, 0.3, 2.1, 1.1, 1.21)
    obs.update(np.zeros(1), np.zeros(1), 0.0)
    h = 0.01
    v = np.array([0.05])
    vh0, dh0 = obs.v_hat.copy(), obs.d_hat.copy()
    obs.update(v, np.zeros(1), h)
    e = v - obs.v_hat
    k1, k2, k3, k4 = obs.k
    # v_hat_k = v_hat_{k-1} + h (d_hat_k + k1 |e|^1/2 sign e + k2 e), d_hat_k = d_hat_{k-1} + h (k3 sign e + k4 e)
    assert np.allclose(obs.d_hat, dh0 + h * (k3 * np.sign(e) + k4 * e))
    assert np.allclose(obs.v_hat, vh0 + h * (obs.d_hat + k1 * np.sqrt(np.abs(e)) * np.sign(e) + k2 * e))
