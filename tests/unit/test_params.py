"""rtd's parameter service (daemon.params): table, protocol, validation of sets, state file overlay, FTP NACK.

No timing assertions; sockets only on 127.0.0.1 with ephemeral ports; every loop bounded."""
from __future__ import annotations

import json
import math
import struct
import time
import tomllib
from pathlib import Path

import pytest

from daemon import params as P
from daemon.config import config_from_dict, load_config
from daemon.main import main as rtd_main
from sitl.demo import toml_dumps
from vehicle.params import ConfigError
from wire.mavlink import M, Link, new_mav

ROOT = Path(__file__).resolve().parents[2]
SITL_TOML = ROOT / "daemon" / "config" / "sitl.toml"


class FakeLink:
    def __init__(self, name="gcs"):
        self.name = name
        self.sent = []

    def send(self, m):
        self.sent.append(m)
        return True

    def values(self):
        return [m for m in self.sent if m.get_type() == "PARAM_VALUE"]


class Harness:
    def __init__(self, cfg):
        self.armed = False
        self.applied = []
        self.texts = []
        self.svc = P.ParamService(cfg, lambda: self.armed, lambda c, ctrl: self.applied.append((c, ctrl)),
                                  lambda sev, text: self.texts.append((sev, text)), 1, 191, threaded=False)

    def drain(self, n=100):
        for _ in range(n):
            if not self.svc.pending and not self.svc.sets and not self.svc._done:
                return
            self.svc.service()


def _cfg(tmp_path=None, **keys):
    d = tomllib.loads(SITL_TOML.read_text())
    for k, v in keys.items():
        P._set_key(d, k.replace("__", "."), v)
    if tmp_path is None:
        return config_from_dict(d)
    p = tmp_path / "rtd.toml"
    p.write_text(toml_dumps(d))
    return load_config(p)


def req_list(ts=1, tc=191):
    return M.MAVLink_param_request_list_message(ts, tc)


def req_read(name=b"", index=-1, ts=1, tc=191):
    return M.MAVLink_param_request_read_message(ts, tc, name, index)


def pset(name: str, value: float, ts=1, tc=191):
    return M.MAVLink_param_set_message(ts, tc, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)


def received(msg, sysid: int, compid: int):
    """`msg` as rtd would receive it from (sysid, compid): packed and parsed."""
    buf = msg.pack(new_mav(sysid, compid))
    (m,) = new_mav(1, 191).parse_buffer(buf)
    return m


def _name(m):
    return P._name(m.param_id)


# ---- the table -------------------------------------------------------------------------------------------

def test_table_names_types_and_doc():
    names = [p.name for p in P.PARAMS]
    assert len(set(names)) == len(names) and all(1 <= len(n) <= 16 and n.upper() == n for n in names)
    assert {"BLF_K1", "BND_RHO01", "SAF_MAX_SPEED", "LOOP_RATE_HZ"} <= set(names)
    assert {p.ptype for p in P.PARAMS} == {P.ParamType.REAL32, P.ParamType.INT32}
    doc = (ROOT / "docs" / "daemon.md").read_text()
    assert P.markdown_table() in doc, "docs/daemon.md parameter table is out of date (python -m daemon.params)"


def test_values_come_from_the_configuration():
    cfg = _cfg(controller__blf__k1=0.7, boundaries__rho_01=2.5, safety__max_speed_m_s=2.0, loop__rate_hz=50.0)
    v = {p.name: P.value_of(cfg, p) for p in P.PARAMS}
    assert v["BLF_K1"] == 0.7 and v["BND_RHO01"] == 2.5 and v["SAF_MAX_SPEED"] == 2.0 and v["LOOP_RATE_HZ"] == 50.0
    assert v["BLF_K2"] == P.default_of(P.PARAMS[P.INDEX["BLF_K2"]]) == 2.1 and v["BLF_OBS_LAG"] == 1


def test_float32_decimal():
    f32 = struct.unpack("<f", struct.pack("<f", 0.4))[0]
    assert f32 != 0.4 and P.float32_decimal(f32) == 0.4 and P.float32_decimal(2.1) == 2.1
    assert P.float32_decimal(1e-3) == 1e-3 and P.float32_decimal(12345.678) == 12345.678


# ---- list and read ------------------------------------------------------------------------------------------

def test_request_list_is_answered_a_few_per_iteration_with_count_and_index():
    h = Harness(_cfg())
    lk = FakeLink()
    h.svc.on_message(lk, req_list())
    assert lk.values() == []                       # nothing in the receiving call itself
    per_call = []
    for _ in range(50):
        before = len(lk.values())
        h.svc.service()
        per_call.append(len(lk.values()) - before)
        if not h.svc.pending:
            break
    vals = lk.values()
    assert max(per_call) == P.PER_ITERATION and len(per_call) == math.ceil(len(P.PARAMS) / P.PER_ITERATION)
    assert [m.param_index for m in vals] == list(range(len(P.PARAMS)))
    assert all(m.param_count == len(P.PARAMS) for m in vals)
    assert [_name(m) for m in vals] == [p.name for p in P.PARAMS]
    assert [m.param_type for m in vals] == [int(p.ptype) for p in P.PARAMS]
    k1 = vals[P.INDEX["BLF_K1"]]
    assert abs(k1.param_value - 0.3) < 1e-7


def test_request_read_by_name_and_index_and_addressing():
    h = Harness(_cfg())
    lk = FakeLink()
    h.svc.on_message(lk, req_read(b"BND_RHO01"))
    h.svc.on_message(lk, req_read(b"", P.INDEX["LOOP_RATE_HZ"]))
    h.svc.on_message(lk, req_read(b"NO_SUCH"))               # unknown: no answer
    h.svc.on_message(lk, req_read(b"BLF_K1", -1, tc=1))       # the autopilot's, not ours
    h.svc.on_message(lk, req_read(b"BLF_K2", -1, ts=0, tc=0))  # broadcast read: answered
    h.drain()
    assert [_name(m) for m in lk.values()] == ["BND_RHO01", "LOOP_RATE_HZ", "BLF_K2"]
    assert lk.values()[1].param_value == 100.0


# ---- set --------------------------------------------------------------------------------------------------------

def test_set_accepted_disarmed_applies_persists_and_echoes(tmp_path):
    cfg = _cfg(tmp_path)
    assert cfg.state_path == tmp_path / "rtd.params.json" and not cfg.state_path.exists()
    h = Harness(cfg)
    lk = FakeLink()
    h.svc.on_message(lk, pset("BLF_K1", 0.4))
    h.drain()
    (echo,) = lk.values()
    assert _name(echo) == "BLF_K1" and abs(echo.param_value - 0.4) < 1e-7 and echo.param_index == P.INDEX["BLF_K1"]
    (new, ctrl), = h.applied
    assert new.controller_tables["blf"]["k1"] == 0.4 and ctrl.gains.k1 == 0.4
    assert json.loads(cfg.state_path.read_text()) == {"version": 1, "params": {"controller.blf.k1": 0.4}}
    assert h.svc.counts["sets_accepted"] == 1 and "BLF_K1 = 0.4" in h.texts[-1][1]
    # the next start sees it, and --check says so
    again = load_config(tmp_path / "rtd.toml")
    assert again.controller_tables["blf"]["k1"] == 0.4 and again.overlay == {"controller.blf.k1": 0.4}
    assert load_config(tmp_path / "rtd.toml", overlay=False).controller_tables["blf"].get("k1") is None


def test_set_refused_while_armed_echoes_old_value(tmp_path):
    cfg = _cfg(tmp_path)
    h = Harness(cfg)
    h.armed = True
    lk = FakeLink()
    h.svc.on_message(lk, pset("BLF_K1", 0.4))
    h.drain()
    (echo,) = lk.values()
    assert abs(echo.param_value - 0.3) < 1e-7 and h.applied == [] and not cfg.state_path.exists()
    assert "armed" in h.texts[-1][1] and h.svc.counts["sets_refused"] == 1


@pytest.mark.parametrize("name, value, why", [
    ("BLF_BETA1", 0.2, "beta > 1/4"),                 # the law's feasibility condition (Theorem 1)
    ("BND_RHOINF1", 0.2, "sqrt(eps_1b)"),             # rho_inf1^2 must exceed eps_1b
    ("BND_RHO01", 0.4, "shrink"),                     # below rho_inf1
    ("LOOP_RATE_HZ", 3.0, "freshness_timeout_s"),     # one period would exceed the freshness timeout
    ("LOOP_RATE_HZ", 5000.0, "rate_hz"),
    ("SAF_MAX_SPEED", -1.0, "safety.max_speed_m_s"),
    ("BLF_K1", math.nan, "finite"),
    ("BLF_OBS_LAG", 0.5, "0 or 1"),
])
def test_set_refused_when_the_configuration_would_not_validate(tmp_path, name, value, why):
    cfg = _cfg(tmp_path)
    h = Harness(cfg)
    lk = FakeLink()
    h.svc.on_message(lk, pset(name, value))
    h.drain()
    (echo,) = lk.values()
    old = P.value_of(cfg, P.PARAMS[P.INDEX[name]])
    assert abs(echo.param_value - old) < 1e-6 * max(1.0, abs(old))
    assert h.applied == [] and not cfg.state_path.exists()
    assert why in h.texts[-1][1] and name in h.texts[-1][1]


def test_config_file_error_message_is_the_same_as_for_a_set():
    """The refusal text is config_from_dict's own error (the same as the config file would get)."""
    d = tomllib.loads(SITL_TOML.read_text())
    P._set_key(d, "controller.blf.beta_1", 0.2)
    with pytest.raises(ConfigError) as e:
        config_from_dict(d)
    h = Harness(_cfg())
    h.svc.on_message(FakeLink(), pset("BLF_BETA1", 0.2))
    h.drain()
    assert str(e.value) in h.texts[-1][1]


def test_set_ignores_broadcast_and_other_components_and_refuses_unknown():
    h = Harness(_cfg())
    lk = FakeLink()
    h.svc.on_message(lk, pset("BLF_K1", 0.4, ts=0, tc=0))
    h.svc.on_message(lk, pset("BLF_K1", 0.4, tc=1))
    h.drain()
    assert lk.sent == [] and h.applied == [] and h.texts == []
    h.svc.on_message(lk, pset("NOPE", 1.0))
    h.drain()
    assert lk.sent == [] and "no such parameter" in h.texts[-1][1]


def test_loop_rate_set_takes_effect_in_a_daemon(tmp_path):
    """Through a real Daemon: PARAM_SET over UDP, the loop applies it (period, scheduler, controller)."""
    from daemon.loop import Daemon
    from runtime.scheduler import DeadlineScheduler
    cfg = _cfg(tmp_path, links__vehicle="udp:127.0.0.1:0", links__gcs="udpin:127.0.0.1:0", loop__clock="wall")
    dm = Daemon.from_config(cfg)
    cli = None
    try:
        port = int(dm.links.gcs.local_address.rsplit(":", 1)[1])
        cli = Link(f"udpout:127.0.0.1:{port}", "test", 255, 190)
        dm.sched = dm.feed.sched = DeadlineScheduler(dm.period, 0.0)
        old_ctrl = dm.ctrl
        cli.send(pset("LOOP_RATE_HZ", 50.0))
        got = []
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not got:
            dm.service_links(False)
            dm.params.service()
            got = [m for m in cli.read() if m.get_type() == "PARAM_VALUE"]
            time.sleep(0.005)
        assert got and _name(got[0]) == "LOOP_RATE_HZ" and got[0].param_value == 50.0
        assert dm.period == dm.stats.period == dm.sched.period == 0.02 and dm.cfg.loop.rate_hz == 50.0
        assert dm.ctrl is not old_ctrl
    finally:
        if cli is not None:
            cli.close()
        dm.close()


# ---- state file ------------------------------------------------------------------------------------------------

def test_overlay_in_check_and_errors(tmp_path, capsys):
    _cfg(tmp_path)
    sp = tmp_path / "rtd.params.json"
    P.write_state(sp, {"boundaries.rho_01": 2.5, "controller.blf.observer_thruster_lag": False})
    assert rtd_main(["--config", str(tmp_path / "rtd.toml"), "--check"]) == 0
    err = capsys.readouterr().err
    assert "overlay from" in err and "BND_RHO01" in err and "boundaries.rho_01 = 2.5" in err and "(file 3.0)" in err and "(default 1)" in err
    assert "BLF_OBS_LAG" in err
    # an overlay that no longer validates with the file: exit 2, naming the state file
    P.write_state(sp, {"boundaries.rho_01": 0.1})
    assert rtd_main(["--config", str(tmp_path / "rtd.toml"), "--check"]) == 2
    assert "params.state_file" in capsys.readouterr().err
    P.write_state(sp, {"boundaries.nope": 1.0})
    with pytest.raises(ConfigError, match="not a parameter key"):
        load_config(tmp_path / "rtd.toml")
    sp.write_text("{not json")
    with pytest.raises(ConfigError, match="params.state_file"):
        load_config(tmp_path / "rtd.toml")


def test_state_file_key_and_atomic_write(tmp_path):
    d = tomllib.loads(SITL_TOML.read_text())
    d["params"] = {"state_file": "state/p.json"}
    (tmp_path / "state").mkdir()
    (tmp_path / "rtd.toml").write_text(toml_dumps(d))
    cfg = load_config(tmp_path / "rtd.toml")
    assert cfg.state_path == tmp_path / "state" / "p.json"
    P.write_state(cfg.state_path, {"loop.rate_hz": 50.0})
    assert sorted(x.name for x in (tmp_path / "state").iterdir()) == ["p.json"]      # no temporary left
    assert load_config(tmp_path / "rtd.toml").loop.rate_hz == 50.0


def test_unwritable_state_file_refuses_the_set(tmp_path):
    d = tomllib.loads(SITL_TOML.read_text())
    d["params"] = {"state_file": str(tmp_path / "missing-dir" / "p.json")}
    (tmp_path / "rtd.toml").write_text(toml_dumps(d))
    h = Harness(load_config(tmp_path / "rtd.toml"))
    lk = FakeLink()
    h.svc.on_message(lk, pset("BLF_K1", 0.4))
    h.drain()
    assert h.applied == [] and "cannot write the state file" in h.texts[-1][1]
    assert abs(lk.values()[0].param_value - 0.3) < 1e-7


# ---- FTP ----------------------------------------------------------------------------------------------------

def test_ftp_open_is_nacked_for_the_sender():
    h = Harness(_cfg())
    lk = FakeLink()
    name = b"@PARAM/param.pck?withdefaults=1"
    hdr = struct.pack("<HBBBBBBI", 7, 3, P.FTP_OPEN_FILE_RO, len(name), 0, 0, 0, 0)
    payload = list(hdr + name) + [0] * (251 - len(hdr) - len(name))
    req = received(M.MAVLink_file_transfer_protocol_message(0, 1, 191, payload), 255, 230)
    h.svc.on_message(lk, req)
    (r,) = lk.sent
    seq, session, opcode, size, req_op = struct.unpack_from("<HBBBB", bytes(r.payload), 0)
    assert (r.target_system, r.target_component) == (255, 230)
    assert (seq, session, opcode, size, req_op) == (8, 3, P.FTP_NACK, 1, P.FTP_OPEN_FILE_RO)
    assert r.payload[12] == P.FTP_ERR_FILE_NOT_FOUND and h.svc.counts["ftp_nacks"] == 1


def test_set_armed_while_being_checked_is_refused_and_the_old_state_kept(tmp_path):
    cfg = _cfg(tmp_path)
    P.write_state(cfg.state_path, {"boundaries.rho_01": 2.5})
    cfg = load_config(tmp_path / "rtd.toml")
    h = Harness(cfg)
    lk = FakeLink()
    h.svc.on_message(lk, pset("BLF_K1", 0.4))      # judged (threaded=False: at once), not yet applied
    h.armed = True                                  # an arm arrives before the loop applies it
    h.drain()
    assert h.applied == [] and "armed while" in h.texts[-1][1] and abs(lk.values()[0].param_value - 0.3) < 1e-7
    assert load_config(tmp_path / "rtd.toml").overlay == {"boundaries.rho_01": 2.5}
