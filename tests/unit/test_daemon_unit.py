"""Unit tests of rtd: config validation, odometry sanity, fail-safe state machine, scheduler, tick logic.

No timing assertions; sockets only on 127.0.0.1 with ephemeral ports; every loop bounded."""
from __future__ import annotations

import math
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from wire import telemetry
from wire.telemetry import Fault
from daemon.config import config_from_dict, load_config
from daemon.loop import Daemon
from runtime.scheduler import DeadlineScheduler
from daemon.main import main as rtd_main
from wire.mavlink import M, Link, new_mav, odometry, parse_url, statustexts
from daemon.safety import FaultReport, Mode, SafetyMachine
from wire.odometry import OdometryLimits, check_odometry, odometry_state, reason_key
from vehicle.kinematics import euler_to_quaternion
from vehicle.params import ConfigError

ROOT = Path(__file__).resolve().parents[2]
SITL_TOML = ROOT / "daemon" / "config" / "sitl.toml"
FIELD_TOML = ROOT / "daemon" / "config" / "field-example.toml"


def base_config() -> dict:
    return tomllib.loads(SITL_TOML.read_text())


def with_key(d: dict, dotted: str, value):
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    parts = dotted.split(".")
    cur = d
    for p in parts[:-1]:
        cur[p] = dict(cur.get(p, {}))
        cur = cur[p]
    cur[parts[-1]] = value
    return d


# ---- config ---------------------------------------------------------------------------------------------

def test_shipped_configs_validate():
    c = load_config(SITL_TOML)
    assert c.lockstep and c.arming.auto_arm and c.output == "mavlink"
    f = load_config(FIELD_TOML)
    assert f.loop.clock == "wall" and not f.arming.auto_arm and f.links.vehicle.startswith("/dev/")


@pytest.mark.parametrize("key, value", [
    ("loop.rate_hz", 0.0),
    ("loop.rate_hz", "fast"),
    ("loop.clock", "gps"),
    ("loop.rate", 100.0),                       # unknown key
    ("links.vehicle", "udpout:127.0.0.1"),      # no port
    ("links.vehicle", "bogus:1:2"),
    ("links.gcs", "udpin:127.0.0.1:99999"),
    ("links.source_system", 0),
    ("safety.freshness_timeout_s", -1.0),
    ("safety.freshness_timeout_s", 0.001),      # shorter than one period
    ("safety.frame_ids", []),
    ("safety.quaternion_tolerance", "x"),
    ("arming.auto_arm", "yes"),
    ("arming.arm_healthy_s", -0.5),
    ("telemetry.rate_hz", 0.0),
    ("log.format", "xml"),
    ("log.path", "/tmp/x.csv"),
    ("controller.type", "pid"),
    ("controller.blf.k1", "x"),
    ("controller.blf.no_such_gain", 1.0),
    ("boundaries.rho_inf1", 0.1),               # outer radius below sqrt(eps_1b)
    ("boundaries.centre", "middle"),            # not "paper" or "start"
    ("reference.type", "spiral"),
    ("output", "serial"),
    ("vehicle", "/nonexistent/vehicle.toml"),
    ("telemetri", {}),                          # unknown table
])
def test_config_errors_name_the_key(key, value):
    d = with_key(base_config(), key, value)
    with pytest.raises(ConfigError) as ei:
        config_from_dict(d)
    msg = str(ei.value)
    top = key.split(".")[0]
    if top == "safety" and key.endswith("freshness_timeout_s"):
        assert msg.startswith("safety.freshness_timeout_s"), msg
    elif top in ("output", "vehicle", "telemetri"):
        assert msg.startswith(top), msg
    else:
        assert msg.startswith(key), msg


def test_missing_reference_named():
    d = base_config()
    del d["reference"]
    with pytest.raises(ConfigError, match=r"^reference"):
        config_from_dict(d)


def test_can_output_is_a_clean_hook():
    d = with_key(base_config(), "output", "can")
    d["can"] = {"interface": "virtual"}
    try:
        cfg = config_from_dict(d)
    except ConfigError as e:                       # can_io.make_output not written yet: a config error
        assert str(e).startswith(("output", "can")), e
        return
    assert cfg.output == "can" and cfg.can == {"interface": "virtual"}


def test_can_table_parsed_once_into_the_config():
    pytest.importorskip("can")
    from wire.dronecan import CanSettings
    d = with_key(base_config(), "output", "both")
    d["can"] = {"interface": "virtual", "channel": "rt-cfg", "node_id": 12}
    cfg = config_from_dict(d)
    assert isinstance(cfg.can_settings, CanSettings) and cfg.can_settings.node_id == 12
    assert cfg.can_settings.bus_kwargs["interface"] == "virtual"
    assert config_from_dict(base_config()).can_settings is None           # output = "mavlink": none


def test_main_exit_2_without_traceback(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text('[loop]\nrate_hz = -5\n[reference]\ntype = "paper_dubins"\n')
    assert rtd_main(["--config", str(p)]) == 2
    err = capsys.readouterr().err
    assert "loop.rate_hz" in err and "Traceback" not in err
    p.write_text("not = [toml")
    assert rtd_main(["--config", str(p)]) == 2
    assert rtd_main(["--config", str(tmp_path / "missing.toml")]) == 2


def test_console_script_exit_2(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[arming]\nauto_arm = 1\n[reference]\ntype = "paper_dubins"\n')
    r = subprocess.run([sys.executable, "-m", "daemon.main", "--config", str(p)], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2
    assert "arming.auto_arm" in r.stderr and "Traceback" not in r.stderr


def test_url_parsing():
    assert parse_url("udpin:127.0.0.1:14550").kind == "udpin"
    assert parse_url("udp:0.0.0.0:0").kind == "udpin"
    u = parse_url("udpout:127.0.0.1:14560")
    assert (u.kind, u.host, u.port) == ("udpout", "127.0.0.1", 14560)
    s = parse_url("/dev/ttyUSB0,57600")
    assert (s.kind, s.device, s.baud) == ("serial", "/dev/ttyUSB0", 57600)
    for bad in ("", "udpin:1.2.3.4", "udpout:h:0", "mcast:", "foo:bar", "/dev/tty,x"):
        with pytest.raises(ValueError):
            parse_url(bad)


# ---- odometry sanity ------------------------------------------------------------------------------------

_tx = new_mav(1, 197)
_rx = new_mav(1, 191)


def wire(msg):
    """Pack + parse through pymavlink: fields come back float32 as on the wire."""
    buf = msg.pack(_tx)
    _rx.buf = bytearray()
    _rx.buf_index = 0
    out = _rx.parse_buffer(buf)
    assert out and out[0].get_type() == msg.get_type()
    return out[0]


ETA = np.array([1.0, -2.0, 2.5, 0.1, -0.2, 2.9])
NU = np.array([0.2, -0.1, 0.05, 0.01, -0.02, 0.3])


def odo(t_us=1000, eta=ETA, nu=NU, **kw):
    return wire(odometry(t_us, eta, nu, **kw))


def test_good_odometry_and_state_roundtrip():
    m = odo()
    assert check_odometry(m, None, None, OdometryLimits()) is None
    assert check_odometry(m, 999, 0, OdometryLimits()) is None
    eta, nu = odometry_state(m)
    assert np.allclose(eta, ETA, atol=1e-6) and np.allclose(nu, NU, atol=1e-6)


@pytest.mark.parametrize("mk, key", [
    (lambda: odo(eta=np.array([math.nan, 0, 0, 0, 0, 0])), "nonfinite"),
    (lambda: odo(nu=np.array([0, math.inf, 0, 0, 0, 0])), "nonfinite"),
    (lambda: odo(quat=(math.nan, 0, 0, 1)), "nonfinite"),
    (lambda: odo(quat=(1.1, 0.0, 0.0, 0.0)), "quaternion"),
    (lambda: odo(quat=(0.0, 0.0, 0.0, 0.0)), "quaternion"),
    (lambda: odo(nu=np.array([5.0, 0, 0, 0, 0, 0])), "limits"),
    (lambda: odo(nu=np.array([0, 0, 0, 0, 0, 9.0])), "limits"),
    (lambda: odo(eta=np.array([2e4, 0, 0, 0, 0, 0])), "limits"),
    (lambda: odo(frame_id=M.MAV_FRAME_BODY_FRD), "frame"),
    (lambda: odo(child_frame_id=M.MAV_FRAME_LOCAL_NED), "frame"),
    (lambda: odo(quality=-1), "quality"),
])
def test_insane_odometry_rejected(mk, key):
    r = check_odometry(mk(), None, None, OdometryLimits())
    assert r is not None and reason_key(r) == key, r


def test_time_must_increase_unless_reset():
    lim = OdometryLimits()
    assert reason_key(check_odometry(odo(1000), 1000, 0, lim)) == "time"      # duplicate
    assert reason_key(check_odometry(odo(900), 1000, 0, lim)) == "time"       # out of order
    assert check_odometry(odo(900, reset_counter=1), 1000, 0, lim) is None   # source restarted


def test_system_filter():
    lim = OdometryLimits(system_id=7)
    assert reason_key(check_odometry(odo(), None, None, lim)) == "system"


# ---- fail-safe state machine ----------------------------------------------------------------------------

def kinds(events):
    return [e.kind for e in events]


def test_starts_disarmed_and_arm_needs_healthy_odometry():
    sm = SafetyMachine(recovery_s=1.0, arm_healthy_s=0.5)
    assert sm.mode == Mode.DISARMED and not sm.output_enabled
    ok, ev = sm.arm(0.0)
    assert not ok and kinds(ev) == ["arm_rejected"]
    sm.observe(0.0, None)
    ok, _ = sm.arm(0.2)                   # healthy only 0.2 s < 0.5 s
    assert not ok
    sm.observe(0.5, None)
    ok, ev = sm.arm(0.5)
    assert ok and kinds(ev) == ["armed"] and ev[0].reset
    assert sm.mode == Mode.ACTIVE and sm.output_enabled


def test_fault_trips_in_the_same_tick_and_recovery_needs_continuous_health():
    sm = SafetyMachine(recovery_s=1.0, arm_healthy_s=0.0)
    sm.observe(0.0, None)
    assert sm.arm(0.0)[0]
    ev = sm.observe(0.01, FaultReport(Fault.ODOM_STALE, "odometry stale 0.21 s > 0.2 s"))
    assert kinds(ev) == ["failsafe"] and ev[0].severity == 2
    assert sm.mode == Mode.FAILSAFE and not sm.output_enabled
    assert sm.observe(0.02, FaultReport(Fault.ODOM_STALE, "odometry stale")) == []          # no repeated events
    sm.observe(0.10, None)                                     # healthy again from 0.10
    sm.observe(0.60, None)
    sm.observe(0.70, FaultReport(Fault.ODOM_INSANE, "odometry rejected (nonfinite)"))          # streak broken
    sm.observe(0.80, None)
    assert sm.observe(1.70, None) == [] and sm.mode == Mode.FAILSAFE   # only 0.9 s since 0.80
    ev = sm.observe(1.80, None)
    assert kinds(ev) == ["recovered"] and ev[0].reset and sm.mode == Mode.ACTIVE
    assert sm.failsafe_count == 1


def test_disarm_and_failsafe_disarms():
    sm = SafetyMachine(recovery_s=0.0, arm_healthy_s=0.0, failsafe_disarms=True)
    sm.observe(0.0, None)
    sm.arm(0.0)
    ev = sm.observe(0.1, FaultReport(Fault.LAW, "law exception: ZeroDivisionError"))
    assert kinds(ev) == ["failsafe", "disarmed"] and sm.mode == Mode.DISARMED
    sm.observe(0.2, None)
    assert sm.mode == Mode.DISARMED                      # no silent re-arm
    assert sm.arm(0.2)[0] and sm.mode == Mode.ACTIVE
    ok, ev = sm.disarm()
    assert ok and kinds(ev) == ["disarmed"] and sm.mode == Mode.DISARMED


def test_forced_arm_waits_for_health():
    sm = SafetyMachine(recovery_s=0.5, arm_healthy_s=1.0)
    ok, ev = sm.arm(0.0, force=True)
    assert ok and sm.armed and sm.mode == Mode.FAILSAFE
    sm.observe(0.0, None)
    sm.observe(0.4, None)
    assert sm.mode == Mode.FAILSAFE
    assert kinds(sm.observe(0.5, None)) == ["recovered"]


def test_auto_arm_only_once():
    sm = SafetyMachine(recovery_s=0.0, arm_healthy_s=0.0, auto_arm=True)
    assert kinds(sm.observe(0.0, FaultReport(Fault.ODOM_MISSING, "odometry missing"))) == []
    assert kinds(sm.observe(0.01, None)) == ["armed"]
    sm.disarm()
    for k in range(10):
        assert sm.observe(0.02 + k * 0.01, None) == []
    assert sm.mode == Mode.DISARMED


# ---- scheduler ------------------------------------------------------------------------------------------

def test_scheduler_no_drift_with_fake_clock():
    """Deadlines stay on t0 + k P whatever the tick durations; overruns are counted, slots skipped."""
    rng = np.random.default_rng(1)
    P = 0.01
    t0 = 1234.5678
    s = DeadlineScheduler(P, t0)
    now = t0
    injected = 0
    for k in range(100_000):
        assert now <= s.deadline + 1e-12 or k == 0
        now = s.deadline                          # the fake clock wakes exactly at the deadline
        work = rng.uniform(0.1, 0.9) * P          # normal tick
        if k % 997 == 5:
            work = 2.5 * P                        # an overrun: misses 2 deadlines
            injected += 1
        now += work
        s.advance(now)
    assert s.overruns == injected
    assert s.skipped == 2 * injected
    assert s.k == 100_000 + s.skipped
    # absolute grid: no accumulated error after 1e5 periods
    assert s.deadline == pytest.approx(t0 + s.k * P, abs=1e-9)
    assert (s.deadline - t0) / s.k == pytest.approx(P, rel=1e-12)


def test_scheduler_resumes_on_grid_after_long_stall():
    s = DeadlineScheduler(0.01, 0.0)
    s.advance(0.005)
    assert s.deadline == pytest.approx(0.01)
    s.advance(1.2345)                             # stalled for > 120 periods
    assert s.overruns == 1 and s.deadline == pytest.approx(1.24) and s.deadline > 1.2345


# ---- tick logic of the daemon (real sockets on loopback, fake clock, no processes) -------------------------

class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class CaptureOutput:
    name = "capture"

    def __init__(self):
        self.sent = []
        self.failed = 0

    def send(self, commands, time_usec, armed):
        self.sent.append((np.array(commands, dtype=float), time_usec, armed))
        return True

    def service(self, now):
        pass

    def close(self):
        pass

    def counters(self):
        return {"sent": len(self.sent)}


class RecordingLink:
    """A real `Link` that also keeps every message sent on it (STATUSTEXT reassembled by `statustexts`)."""

    def __init__(self, link):
        self.link = link
        self.sent = []

    def __getattr__(self, name):
        return getattr(self.link, name)

    def fileno(self):
        return self.link.fileno()

    def send(self, m):
        self.sent.append(m)
        return self.link.send(m)

    def statustexts(self) -> list[tuple[int, str]]:
        out, cur = [], None
        for m in self.sent:
            if m.get_type() != "STATUSTEXT":
                continue
            text = (m.text.decode() if isinstance(m.text, (bytes, bytearray)) else m.text).rstrip("\x00")
            if m.id == 0 or m.chunk_seq == 0:
                cur = [int(m.severity), text]
                out.append(cur)
            else:
                cur[1] += text
        return [tuple(t) for t in out]


def build_daemon(cfg, clock=None, outputs=None):
    """A Daemon on the links of `cfg` (the vehicle link recorded) and `outputs` (default: those of cfg)."""
    from daemon.assemble import open_links, open_outputs
    from daemon.link_set import LinkSet
    real = open_links(cfg)
    links = LinkSet(RecordingLink(real.vehicle), real.gcs, cfg.telemetry.on_vehicle_link)
    if outputs is None:
        outputs = open_outputs(cfg, links.vehicle)
    return Daemon(cfg, links, outputs, clock=clock) if clock is not None else Daemon(cfg, links, outputs)


def quiet_config() -> dict:
    """base_config on a loopback vehicle link, no GCS, with the arm gate and the breach policy out of the way:
    ETA is far from the reference (yaw error 2.9 rad), and these tests are not about them
    (tests/unit/test_breach_policy.py is)."""
    d = base_config()
    d = with_key(d, "links.vehicle", "udpin:127.0.0.1:0")
    d = with_key(d, "links.gcs", "")
    d = with_key(d, "arming.check_funnel", False)
    d = with_key(d, "safety.breach_grace_s", 10.0)
    return with_key(d, "safety.divergence_growth_m", 1000.0)


def make_daemon(**over):
    d = quiet_config()
    for k, v in over.items():
        d = with_key(d, k.replace("__", "."), v)
    cfg = config_from_dict(d)
    clock = FakeClock()
    cap = CaptureOutput()
    dm = build_daemon(cfg, clock, [cap])
    return dm, clock, cap


def feed(dm, clock, k, eta=ETA, nu=NU, dt=0.01, **kw):
    """One ODOMETRY through the daemon's lockstep path (a tick on an accepted or insane message)."""
    m = odo(int(round(k * dt * 1e6)), eta, nu, **kw)
    return dm.on_odometry(m, clock(), tick=True)


def test_daemon_disarmed_sends_neutral_then_arms():
    dm, clock, cap = make_daemon(arming__auto_arm=False, arming__arm_healthy_s=0.0)
    try:
        eta = ETA.copy()
        eta[:3] += 1.0                            # a large error: the law would push hard
        for k in range(20):
            clock.t += 0.001
            feed(dm, clock, k, eta)
        assert len(cap.sent) == 20 and all(not c.any() and not armed for c, _, armed in cap.sent)
        ok, _ = dm.safety.arm(dm.safety_now)
        assert ok
        clock.t += 0.001
        feed(dm, clock, 20, eta)
        c, t_us, armed = cap.sent[-1]
        assert armed and np.abs(c).max() > 0 and t_us == 200000
    finally:
        dm.close()


def test_daemon_stale_and_insane_go_neutral_within_the_tick():
    dm, clock, cap = make_daemon(safety__recovery_s=0.05)
    try:
        for k in range(10):
            clock.t += 0.001
            feed(dm, clock, k)
        assert dm.safety.mode == Mode.ACTIVE and cap.sent[-1][2]
        # insane odometry: neutral in its own tick
        clock.t += 0.001
        acc, ins = feed(dm, clock, 10, eta=np.array([math.nan, 0, 0, 0, 0, 0]))
        assert ins and dm.safety.mode == Mode.FAILSAFE and not cap.sent[-1][0].any()
        # recovery after 0.05 s (sim time) of healthy odometry
        modes = []
        for k in range(11, 20):
            clock.t += 0.001
            feed(dm, clock, k)
            modes.append(dm.safety.mode)
        assert modes[:5] == [Mode.FAILSAFE] * 5 and modes[-1] == Mode.ACTIVE
        # stale: wall age beyond the timeout -> watchdog tick is neutral
        clock.t += 0.25
        dm.watchdog_tick()
        assert dm.safety.mode == Mode.FAILSAFE and not cap.sent[-1][0].any()
        assert dm.safety.tripped.code == telemetry.Fault.ODOM_STALE and "stale" in dm.safety.tripped.text
    finally:
        dm.close()


@pytest.mark.parametrize("bad", ["raise", "nan"])
def test_daemon_law_exception_is_failsafe(bad):
    dm, clock, cap = make_daemon()
    try:
        for k in range(3):
            clock.t += 0.001
            feed(dm, clock, k)
        assert dm.safety.mode == Mode.ACTIVE

        real = dm.ctrl.step

        def broken(t, eta, nu):
            if bad == "raise":
                raise ZeroDivisionError("boom")
            out = real(t, eta, nu)
            out.command = out.command * math.nan
            return out

        dm.ctrl.step = broken
        clock.t += 0.001
        feed(dm, clock, 3)
        c, _, armed = cap.sent[-1]
        assert not c.any() and np.all(np.isfinite(c)) and not armed
        assert dm.safety.mode == Mode.FAILSAFE and dm.safety.tripped.code == telemetry.Fault.LAW
        assert "law exception" in dm.safety.tripped.text
    finally:
        dm.close()


def test_daemon_duplicate_time_is_ignored_not_a_fault():
    dm, clock, cap = make_daemon()
    try:
        for k in range(3):
            clock.t += 0.001
            feed(dm, clock, k)
        n = len(cap.sent)
        acc, ins = feed(dm, clock, 1)         # replayed older time_usec: answered neutral once (issue 15, 12)
        assert not acc and not ins and len(cap.sent) == n + 1
        assert cap.sent[-1][1] == 10_000 and not cap.sent[-1][2]
        assert dm.odom.rejected["time"] == 1 and dm.safety.mode == Mode.ACTIVE
    finally:
        dm.close()


# ---- link: malformed input is counted, not raised -----------------------------------------------------------

def test_link_counts_malformed_datagrams():
    lk = Link("udpin:127.0.0.1:0", "t", 1, 191)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        addr = ("127.0.0.1", int(lk.local_address.rsplit(":", 1)[1]))
        good = odometry(5, ETA, NU).pack(new_mav(1, 197))
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        flipped = bytearray(good)
        flipped[20] ^= 0x55
        for dg in (b"\x00\x01garbage", bytes(bad_crc), bytes(flipped), good[:30], b"", good,
                   bytes(range(256)) * 4):
            tx.sendto(dg, addr)
        msgs = []
        for _ in range(50):
            msgs += lk.read()
            if lk.rx_datagrams >= 7:
                break
            import select
            select.select([lk], [], [], 0.1)
        assert [m.get_type() for m in msgs] == ["ODOMETRY"]
        assert lk.rx_errors.get("bad_crc", 0) >= 2
        assert lk.rx_errors.get("truncated", 0) >= 1
        assert lk.rx_error_total >= 4
        assert len(lk.clients) == 1                 # only the sender of a valid frame is a peer
    finally:
        tx.close()
        lk.close()


def test_statustext_chunks():
    short = statustexts(2, "x" * 50)
    assert len(short) == 1 and short[0].id == 0
    long = statustexts(2, "y" * 120, chunk_id=7)
    assert [m.chunk_seq for m in long] == [0, 1, 2] and all(m.id == 7 for m in long)


# ---- telemetry table ------------------------------------------------------------------------------------

def test_telemetry_roundtrip_and_doc_table():
    vals = [float(i) for i in range(len(telemetry.FIELDS))]
    msgs = telemetry.build(vals, 123, 4, np.linspace(-1, 1, 8))
    back = [wire(m) for m in msgs]
    d = telemetry.decode_funnel(back[0])
    assert d == telemetry.with_derived({f.key: float(i) for i, f in enumerate(telemetry.FIELDS)})
    assert d["margin_outer"] == d["r_outer"] - d["dist"] and d["rej_total"] == sum(
        d[f.key] for f in telemetry.FIELDS if f.key.startswith("rej_"))
    nvf = {m.name.decode() if isinstance(m.name, bytes) else m.name: m.value
           for m in back if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert nvf["dist"] == telemetry.INDEX["dist"]
    aos = back[-1]
    assert aos.get_type() == "ACTUATOR_OUTPUT_STATUS" and aos.active == 0xFF
    doc = (ROOT / "docs" / "daemon.md").read_text()
    assert telemetry.markdown_table() in doc, "docs/daemon.md telemetry table is out of date"


def test_demo_writes_a_valid_daemon_config(tmp_path):
    from sitl.demo import daemon_config_for, toml_dumps
    from sitl.scenario import load_scenario
    sc = load_scenario("paper")
    text = toml_dumps(daemon_config_for(sc, "paper", "blf", 40000, 40001, tmp_path / "l.npz", False))
    cfg = config_from_dict(tomllib.loads(text))
    assert cfg.lockstep and cfg.links.vehicle == "udpout:127.0.0.1:40000"
    assert cfg.boundaries == sc.boundaries and cfg.reference_table == sc.reference_table


def test_quaternion_convention_matches_kinematics():
    q = euler_to_quaternion(0.1, -0.2, 2.9)
    m = odo(quat=q)
    eta, _ = odometry_state(m)
    assert np.allclose(eta[3:], [0.1, -0.2, 2.9], atol=1e-6)


# ---- per-tick log ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("segment_rows", [0, 5])
def test_ticklog_same_schema_as_in_process(tmp_path, segment_rows):
    from tracking.record import columns, load_log, row
    from daemon.ticklog import TickLogger
    cfg = load_config(SITL_TOML)
    ctrl = cfg.make_controller()
    tl = TickLogger(tmp_path / "ticks.npz", 8, segment_rows, chunk_rows=4)      # exercise chunking
    rows = []
    for k in range(12):
        out = ctrl.step(k * 0.01, ETA, NU)
        tl.append(out, ETA, NU)
        rows.append(row(out, ETA, NU))
    tl.close()
    if segment_rows:
        files = sorted(tmp_path.glob("ticks-*.npz"))
        assert [f.name for f in files] == ["ticks-0001.npz", "ticks-0002.npz", "ticks-0003.npz"]
        parts = [load_log(f) for f in files]
        got = np.concatenate([np.column_stack([p[c] for c in columns(8)]) for p in parts])
    else:
        d = load_log(tmp_path / "ticks.npz")
        assert list(d) == columns(8)
        got = np.column_stack([d[c] for c in columns(8)])
    assert np.array_equal(got, np.array(rows), equal_nan=True)


# ---- COMMAND_LONG handling, statistics file ----------------------------------------------------------------

def test_command_handler_results_and_addressing():
    from daemon.commands import CommandHandler
    sm = SafetyMachine(recovery_s=1.0, arm_healthy_s=0.5)
    h = CommandHandler(sm, 1, 191)

    def cmd(command, p1=0.0, p2=0.0, ts=1, tc=191):
        return wire(M.MAVLink_command_long_message(ts, tc, command, 0, p1, p2, 0, 0, 0, 0, 0))

    assert h.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, ts=2), 0.0, "gcs") is None       # other system
    assert h.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, tc=1), 0.0, "gcs") is None       # other component
    r = h.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), 0.0, "gcs")        # odometry not healthy
    assert r.ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED and kinds(r.events) == ["arm_rejected"]
    assert r.ack.command == M.MAV_CMD_COMPONENT_ARM_DISARM and r.ack.target_system == 1
    assert h.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.5), 0.0, "gcs").ack.result == M.MAV_RESULT_DENIED
    # broadcasts are the autopilot's: ignored silently (no ACK), counted apart from other targets
    for ts, tc in ((0, 0), (1, 0), (0, 191)):
        assert h.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0, ts=ts, tc=tc), 0.0, "gcs") is None
        assert h.handle(cmd(M.MAV_CMD_DO_SET_MODE, 1.0, ts=ts, tc=tc), 0.0, "gcs") is None
    assert not sm.armed and h.ignored == {"broadcast": 6, "other_target": 2}
    r = h.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0), 0.0, "gcs")   # forced
    assert r.ack.result == M.MAV_RESULT_ACCEPTED and sm.armed and kinds(r.events) == ["armed"]
    r = h.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0), 0.0, "gcs")
    assert r.ack.result == M.MAV_RESULT_ACCEPTED and not sm.armed and kinds(r.events) == ["disarmed"]
    r = h.handle(cmd(M.MAV_CMD_DO_SET_MODE, 1.0), 0.0, "gcs")
    assert r.ack.result == M.MAV_RESULT_UNSUPPORTED and r.events == []


def test_stats_file_is_json_without_nan_and_replaced_atomically(tmp_path):
    import json
    from daemon.main import write_stats
    p = tmp_path / "s.json"
    p.write_text("old")
    write_stats(p, {"ticks": 3, "tick_us_p50": math.nan, "outputs": {"can": {"send_us_p99": math.inf}}})
    assert json.loads(p.read_text()) == {"ticks": 3, "tick_us_p50": None, "outputs": {"can": {"send_us_p99": None}}}
    assert [f.name for f in tmp_path.iterdir()] == ["s.json"]


def test_service_links_reads_only_the_links_select_reported():
    """Lockstep reads only the links `ready_links` returned (no empty read of the others per tick); a
    datagram on a link it did not report is read by the next service."""
    import socket as so

    from wire.mavlink import heartbeat, new_mav, ready_links
    dm, clock, cap = make_daemon(links__gcs="udpin:localhost:0")
    tx = so.socket(so.AF_INET, so.SOCK_DGRAM)
    try:
        gcs = dm.links.gcs
        h, port = gcs.local_address.rsplit(":", 1)
        tx.sendto(heartbeat(6, 8, 0, 0, 4).pack(new_mav(255, 190)), (h, int(port)))
        assert ready_links([gcs], 1.0) == [gcs]
        d0 = gcs.rx_datagrams
        dm.service_links(True, None, [dm.links.vehicle])      # select reported the vehicle link only
        assert gcs.rx_datagrams == d0
        dm.service_links(True, None, ready_links(dm.links.all, 1.0))
        assert gcs.rx_datagrams == d0 + 1
        assert ready_links(dm.links.all, 0.0) == []
    finally:
        tx.close()
        dm.close()


def test_lockstep_read_ends_with_the_tick_message():
    """`read_peers(stop_after=id)`: the read ends with the datagram of the tick's message (no empty receive
    after it); what follows it stays for the next read. service_links(True) (lockstep) reads so."""
    import socket as so
    import time

    from wire.mavlink import heartbeat
    dm, clock, cap = make_daemon()
    tx = so.socket(so.AF_INET, so.SOCK_DGRAM)
    try:
        vl = dm.links.vehicle
        mav = new_mav(1, 197)
        h, port = vl.local_address.rsplit(":", 1)
        addr = (h, int(port))
        for k in range(2):
            tx.sendto(odometry(10_000 * (k + 1), ETA, NU).pack(mav), addr)
            tx.sendto(heartbeat(12, 8, 0, 0, 4).pack(mav), addr)
        time.sleep(0.05)
        tick_id = dm.odom.tick_msg_id
        got = [m.get_msgId() for _, m in vl.read_peers(32, 1.0, stop_after=tick_id)]
        assert got == [tick_id] and vl.rx_datagrams == 1
        d0 = dm.stats.ticks
        dm.service_links(True)                    # lockstep: HEARTBEAT, ODOMETRY (a tick), then stops
        assert vl.rx_datagrams == 3 and dm.stats.ticks == d0 + 1
        assert [m.get_msgId() for _, m in vl.read_peers(32, 1.0)] == [M.MAVLINK_MSG_ID_HEARTBEAT]
    finally:
        tx.close()
        dm.close()


def test_estimator_in_rtd_takes_every_accepted_odometry_as_a_sample_at_its_time():
    """[estimator] in rtd: an accepted ODOMETRY is a new sample even when its values repeat (a vehicle at
    rest), and the estimator is told the sample's time; ticks without a new message only predict."""
    dm, clock, cap = make_daemon(estimator__enabled=True, arming__auto_arm=True, arming__arm_healthy_s=0.0)
    calls = []
    real = dm.ctrl.step_sample

    def spy(t, fresh, t_s, eta, nu, attitude=None):
        calls.append((t, fresh, t_s))
        return real(t, fresh, t_s, eta, nu, attitude)

    dm.ctrl.step_sample = spy
    try:
        for k in range(30):                       # the same pose every time
            clock.t += 0.001
            feed(dm, clock, k)
        law = [c for c in calls]
        assert len(law) >= 20, calls
        assert all(fresh for _, fresh, _ in law)          # fails if "new" is judged by the values
        assert all(t_s == t for t, _, t_s in law)         # lockstep: the tick is the sample's time
        n = len(calls)
        dm._tick_body(dm.safety_now, calls[-1][0] + 0.01, 310000)   # a tick with no new ODOMETRY
        assert len(calls) == n + 1 and calls[-1][1] is False
    finally:
        dm.close()
