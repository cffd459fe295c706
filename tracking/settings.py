"""The settings rows of the tables rtd's configuration and a scenario share: `[boundaries]`
(tracking.controller.Boundaries), `[reference]` (tracking.reference.reference_from_table) and the gain
tables `[controller.<law>]` (tracking.laws.gains_for). Plain tuples (key below the table, type, default,
allowed, meaning) so this library needs no import: daemon/config.py and sitl/scenario.py put them into
their `runtime.settings` tables with `rows_under`."""
from __future__ import annotations

REQUIRED = ("required",)       # runtime.settings.rows_under maps it to its REQUIRED marker


def computed(text: str) -> tuple:
    """A default that is not a constant (runtime.settings.Computed): `text` says how it is found."""
    return ("computed", text)


BOUNDARY_ROWS = (
    ("rho_01", "number", 3.0, ">= rho_inf1", "initial outer radius of the distance shell, m: "
     "sqrt(eps_1a(t)) = rho_inf1 + (rho_01 - rho_inf1) e^(-lambda_1 t) (3), Table I"),
    ("rho_inf1", "number", 0.5, "> sqrt(eps_1b)", "final outer radius of the shell, m (Table I)"),
    ("lambda_1", "number", 0.1, ">= 0", "decay rate of the outer radius, 1/s (Table I)"),
    ("eps_1b", "number", 0.09, "> 0", "inner bound: the shell's inner radius is sqrt(eps_1b), m^2 (Table I)"),
    ("rho_02", "number", 0.5, ">= rho_inf2", "initial half-width of the yaw funnel, rad (Table I)"),
    ("rho_inf2", "number", 0.1, "> 0", "final half-width of the yaw funnel, rad (Table I)"),
    ("lambda_2", "number", 0.1, ">= 0", "decay rate of the yaw funnel, 1/s (Table I)"),
    ("restart", "boolean", False, "", "not in the paper: on an outer breach restart the prescribed-time "
     "shell around the vehicle (docs/control-law.md, \"Recovery outside the shell\")"),
    ("restart_margin", "number", 0.2, "> 0", "restarted shell: rho_0' = (1 + restart_margin) d, d the distance "
     "at the breach"),
    ("restart_undershoot", "number", 0.05, "(0, rho_inf1 - sqrt(eps_1b))", "the restarted shell shrinks to "
     "rho_inf1 - restart_undershoot, m, and hands back once it lies inside the original one"),
    ("restart_lambda", "number", 0.0, ">= 0", "decay rate of the restarted shell, 1/s; 0 = lambda_1"),
    ("restart_yaw", "boolean", True, "", "with `restart`: the yaw funnel too, restarted at (1 + restart_yaw_margin) "
     "|yaw error| on a yaw breach; false keeps the shell-only recovery"),
    ("restart_yaw_margin", "number", 0.2, "> 0", "restarted yaw funnel: rho_0' = (1 + restart_yaw_margin) |yaw error|"),
    ("restart_yaw_undershoot", "number", 0.02, "(0, rho_inf2)", "the restarted yaw funnel shrinks to "
     "rho_inf2 - restart_yaw_undershoot, rad, and hands back once it lies inside the original one"),
    ("restart_yaw_lambda", "number", 0.0, ">= 0", "decay rate of the restarted yaw funnel, 1/s; 0 = lambda_2"),
    ("centre", "string", "start", ("start", "paper"), "where V1 is smallest: `start` a sphere through the "
     "vehicle's distance at arm (and at every shell restart), shrinking with the shell to the paper's final one; "
     "`paper` the paper's `(eps_1a + eps_1b)/2` (2.13 m at t = 0 with Table I, whatever the start). Same "
     "guarantee (docs/control-law.md, \"The barrier's centre\"); not a MAVLink parameter"),
)

REFERENCE_ROWS = (
    ("type", "string", REQUIRED, ("paper_dubins", "waypoints", "path"), "`paper_dubins`: the paper's 3-D Dubins "
     "reference (33); `waypoints`: points joined by straight legs and arcs at constant speed; `path`: the "
     "points flown from rest to rest with curvature-continuous corners, each piece at a speed inside the "
     "vehicle's limits (docs/control-law.md, *Feasible references*)"),
    ("frame", "string", computed("`\"paper\"` (paper_dubins), `\"ned\"` (waypoints)"), ("paper", "ned", "armed_pose"),
     "`paper` (paper_dubins only): the paper's frame (z up) mapped to NED; `ned`; `armed_pose`: relative to "
     "the position and heading at arm (x forward, y right, z down)"),
    ("z_d", "number", -2.0, "", "paper_dubins: depth in the paper's frame (z up), m"),
    ("points", "number[][]", REQUIRED, "at least two [x, y, z]", "waypoints: the points, NED (or armed-pose "
     "frame), m"),
    ("speed", "number", REQUIRED, "> 0", "waypoints: the constant speed along the path, m/s"),
    ("turn_radius", "number", 0.0, ">= 0", "waypoints: arcs of this radius replace the interior corners, m"),
    ("yaw", "string | number", "path", "\"path\" or rad", "waypoints: `\"path\"` follows the horizontal "
     "direction of travel (held on vertical legs), or a fixed yaw, rad"),
    ("start_time", "number", 0.0, "", "waypoints: the reference leaves the first point at this time (held there before), s"),
    ("feasibility", "string", "refuse", ("refuse", "retime", "off"), "a `waypoints` / `path` reference beyond the "
     "vehicle's limits (speed, depth rate, accelerations, yaw rate and acceleration, from the vehicle file with "
     "half the thrust kept for the law): `refuse` (the error names the time, point and limit), `retime` (speed "
     "lowered to fit, said by how much) or `off`; refuse by default: a file is fixed before the dive. "
     "`paper_dubins` is not judged"),
)

#: the gain tables [controller.<law>]: (law, what the table is, its rows)
_OBS = "super-twisting observer (18), Table I: "
BLF_GAIN_ROWS = (
    ("beta_1", "number", 0.3, "> 0.25", "z_3 damping of the translational law (24), (27); Theorem 1 needs beta > 1/4 (Table I)"),
    ("beta_2", "number", 0.3, "> 0.25", "z_4 damping of the yaw law (25) (Table I)"),
    ("k1", "number", 0.3, ">= 0", "translational " + _OBS + "the `k1 |v~|^1/2 sign(v~)` term"),
    ("k2", "number", 2.1, ">= 0", "translational " + _OBS + "the `k2 v~` term"),
    ("k3", "number", 1.1, ">= 0", "translational " + _OBS + "`k3 sign(v~)` in `d1_hat_dot`"),
    ("k4", "number", 1.21, ">= 0", "translational " + _OBS + "`k4 v~` in `d1_hat_dot`"),
    ("p1", "number", 0.3, ">= 0", "rotational observer (19), as k1 (Table I)"),
    ("p2", "number", 2.1, ">= 0", "rotational observer (19), as k2 (Table I)"),
    ("p3", "number", 1.1, ">= 0", "rotational observer (19), as k3 (Table I)"),
    ("p4", "number", 1.21, ">= 0", "rotational observer (19), as k4 (Table I)"),
    ("guard_fraction", "number", 1e-3, "(0, 0.5)", "barrier arguments are kept this fraction of the band inside it "
     "(docs/control-law.md)"),
    ("observer_thruster_lag", "boolean", True, "", "not in the paper: feed the observer the wrench the thrusters "
     "deliver through their first-order lag (time constant from the vehicle file) instead of the commanded "
     "wrench, so the lag is not mistaken for a disturbance; false = the observer as published"),
)
_ADAPT_ROWS = (
    ("adapt_when_saturated", "boolean", True, "", "false: hold the adaptive state on ticks after one whose "
     "allocation saturated (conditional integration, anti-windup)"),
    ("adapt_max_dt_s", "number", 0.1, "> 0", "an adaptation step never integrates over more than this, s"),
)
A_GAIN_ROWS = (
    ("delta_a", "number", 0.5, "> 0", "radius of the position region, m (Table I)"),
    ("delta_b", "number", 0.1, "> 0", "half-width of the yaw region, rad (Table I)"),
    ("kappa", "number", 5.0, "> 0", "barrier gain: `dxi = kappa max(0, f_b) e` (Table I)"),
    ("k_s", "number", 5.0, ">= 0", "sign() gain, N (N m for yaw) (Table I)"),
    ("K_d", "number[]", [50.0, 50.0, 50.0, 30.0], "4 numbers > 0", "on `v~ = [u, v, w, r] - v_s` (Table I)"),
    ("K_p", "number[]", [5000.0, 5000.0, 5000.0, 1500.0], "4 numbers > 0, x = y = z", "100 diag(50, 50, 50, 15), "
     "on [x, y, z, psi] (Table I); x, y, z equal: the sphere potential is isotropic"),
    ("inertia_feedforward_sign", "number", 1.0, (1.0, -1.0), "reconstruction: +1: `+M v_s_dot` "
     "(Lyapunov-consistent); -1: as printed"),
    ("sign_boundary_layer", "number", 0.0, ">= 0", "reconstruction: 0: `k_s sign(v~)` as printed; > 0: "
     "`k_s sat(v~ / layer)`"),
    ("rbf_levels", "number[]", [-1.0, -0.5, 0.0, 0.5, 1.0], "at least one", "reconstruction: RBF centre levels "
     "over [-1, 1] (m/s, rad/s)"),
    ("rbf_layout", "string", "diagonal", ("diagonal", "grid"), "reconstruction: `diagonal`: node j at level j on "
     "every input (Liu's book); `grid`: every combination (len(levels)^4 nodes)"),
    ("rbf_width", "number", 1.0, "> 0", "reconstruction: b in `exp(-||x - c_j||^2 / (2 b^2))`; 2 x the level "
     "spacing"),
    ("rbf_gamma", "number", 20.0, ">= 0", "reconstruction: Gamma (scalar), Liu's book"),
    ("rbf_sigma", "number", 0.001, ">= 0", "reconstruction: sigma-modification leakage"),
    ("use_nominal_model", "boolean", False, "", "reconstruction: false: as (34), the network learns all of "
     "C v + D v + g; true: add the nominal n_c, the network learns the rest"),
) + _ADAPT_ROWS
B_GAIN_ROWS = (
    ("eps_1", "number[]", [3 ** 0.5 / 6] * 3 + [0.1], "4 numbers > 0", "region half-widths of the position and "
     "yaw errors, m, m, m, rad (Table I)"),
    ("g1", "number", 2.0, "> 0", "gain of alpha_1 (Table I)"),
    ("eps_2", "number[]", [0.3, 0.3, 0.3, 0.3], "4 numbers > 0", "region half-widths of the velocity errors, "
     "m/s x3, rad/s (Table I)"),
    ("g2", "number", 5.0, "> 0", "gain of the `(g2 + 1) M_eta P1(z2)` term (Table I)"),
    ("Gamma_0", "number[]", [0.1, 0.1, 0.1, 0.01], "4 numbers >= 0", "adaptation gain of rho0 (Table I: "
     "0.1 diag(1, 1, 1, 0.1))"),
    ("Gamma_1", "number[]", [0.1, 0.1, 0.1, 0.01], "4 numbers >= 0", "adaptation gain of rho1 (Table I)"),
    ("Gamma_2", "number[]", [0.1, 0.1, 0.1, 0.01], "4 numbers >= 0", "adaptation gain of rho2 (Table I)"),
    ("Gamma_3", "number[]", [0.01, 0.01, 0.01, 0.001], "4 numbers >= 0", "adaptation gain of rho3 (Table I: "
     "0.01 diag(1, 1, 1, 0.1))"),
    ("k", "number", 1.0, "> 0", "the `k d2^2` weight of the rho updates and alpha_1 (Table I)"),
    ("sigma", "number", 0.05, "> 0", "reconstruction: the positive constant in alpha_1 (m/s, rad/s for yaw)"),
    ("sgn_boundary_layer", "number", 0.0, ">= 0", "reconstruction: 0: sgn_eps as printed (steps at the region "
     "edge); > 0: the switching terms use `sat(d / layer) sign(z)`"),
    ("theta_norm", "string", "vector", ("vector", "per_dof"), "reconstruction: `vector`: `rho3 ||Theta||` as "
     "printed; `per_dof`: `rho3_i |Theta_i|`"),
    ("rho_init", "number", 0.0, ">= 0", "reconstruction: initial value of every rho_hat entry"),
    ("rho_leakage", "number", 0.0, ">= 0", "reconstruction: 0: the rho updates as printed; > 0: "
     "`- leakage * rho_hat` added"),
) + _ADAPT_ROWS
GAIN_TABLES = (
    ("blf", "the BLF law's gains (`tracking.blf.BlfGains`; docs/control-law.md)", BLF_GAIN_ROWS),
    ("a", "comparison A's gains (`tracking.comparison_a.ComparisonAGains`; docs/comparisons.md)", A_GAIN_ROWS),
    ("b", "comparison B's gains (`tracking.comparison_b.ComparisonBGains`; docs/comparisons.md)", B_GAIN_ROWS),
)

#: [estimator] (tracking.estimator.EstimatorSpec; docs/control-law.md, "Noisy and slow odometry")
ESTIMATOR_ROWS = (
    ("enabled", "boolean", False, "", "run the law on the model-based odometry estimate (`tracking/estimator.py`) "
     "instead of the raw odometry; off by default: exact odometry needs none, and the estimate adds its error "
     "to the funnels' margin"),
    ("position_noise_m", "number", 0.01, "> 0", "the odometry's white position noise (standard deviation) the "
     "gains are designed for, m (INS-grade default)"),
    ("attitude_noise_rad", "number", 0.002, "> 0", "the same for the attitude, rad"),
    ("velocity_noise_m_s", "number", 0.01, "> 0", "the same for the body velocity, m/s"),
    ("rate_noise_rad_s", "number", 0.005, "> 0", "the same for the body rates, rad/s"),
    ("acceleration_noise_m_s2", "number", 0.001, "> 0", "white acceleration the nominal model misses (sqrt of "
     "its density, m/s^2/sqrt(Hz)): higher follows faster, smooths less"),
    ("angular_acceleration_noise_rad_s2", "number", 0.02, "> 0", "the same for the rotational axes, "
     "rad/s^2/sqrt(Hz)"),
    ("disturbance_rate_m_s3", "number", 0.002, "> 0", "how fast the estimator's disturbance state may change "
     "(sqrt of the random walk's density), m/s^3/sqrt(Hz)"),
    ("angular_disturbance_rate_rad_s3", "number", 0.01, "> 0", "the same for the rotational axes"),
    ("history_s", "number", 0.5, "[0, 10] s", "samples up to this old (latency) are compared with the estimate "
     "of their own time, s"),
    ("correction_spread_s", "number", 0.1, "[0, 10] s", "a sample's position/velocity correction enters the "
     "law's estimate over this time constant (0 = at once), s"),
    ("angular_correction_spread_s", "number", 0.0, "[0, 10] s", "the same for angles and rates, s"),
    ("effectiveness_time_s", "number", 0.0, "[0, 1000] s", "memory (forgetting time constant) of the online "
     "estimate of the per-axis wrench effectiveness (the plant's inertia against the nominal: x, y, z, yaw) "
     "the prediction over the latency window uses; 0 = off, the nominal model (docs/control-law.md, "
     "\"Latency\"), s"),
    ("model_uncertainty", "number", 0.4, "[0, 1)", "the declared inertia error f: the plant's mass and inertia "
     "within [1 - f, 1 + f] of the vehicle file's; bounds the effectiveness estimate and sets the latency "
     "limit without it"),
    ("effectiveness_residual", "number", 0.1, "[0, 1)", "the error of the identified effectiveness the "
     "latency check assumes when `effectiveness_time_s` > 0 (measured 2-4 % on field-dvl-ahrs)"),
)
