"""Fuzz tests (hypothesis): the ODOMETRY decode + sanity checks and the configuration loader.

Properties: arbitrary input never raises anything but the documented errors, and what is accepted is
finite. Bounded (max_examples, no deadline: the first example imports the laws) so the file costs seconds;
derandomized so CI is repeatable. More examples: HYPOTHESIS_PROFILE=deep ./tasks test tests/unit/test_fuzz.py
"""
from __future__ import annotations

import math
import os
import struct

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from daemon.config import config_from_dict, parse_config_bytes
from daemon.main import one_line
from daemon.odometry_input import OdometryInput
from daemon.safety import FaultReport
from tests.unit.test_daemon_unit import base_config
from vehicle.params import ConfigError
from wire.mavlink import M, new_mav, odometry
from wire.odometry import REJECT_REASONS, OdometryLimits, check_odometry, odometry_state, reason_key

settings.register_profile("ci", max_examples=100, deadline=None, derandomize=True, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("deep", max_examples=5000, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
SLOW = settings.get_profile(PROFILE).max_examples // 2     # the examples that cost ~30 ms each

# ---- ODOMETRY: arbitrary payloads through pymavlink's decoder, then the checks ---------------------------------

ODOM = M.MAVLink_odometry_message
PAYLOAD = struct.Struct("<Q" + "f" * 55 + "BBBBb")      # wire order: time_usec, 3+4+6+42 floats, 5 small ints
assert PAYLOAD.size == ODOM.unpacker.size


def frame(payload: bytes, seq: int = 0, sysid: int = 1, compid: int = 197) -> bytes:
    """A MAVLink 2 ODOMETRY frame with `payload` (trailing zeros truncated, as senders do) and a valid CRC."""
    payload = payload.rstrip(b"\0") or b"\0"
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 255, sysid, compid,
                      ODOM.id & 0xFFFF, ODOM.id >> 16)
    crc = M.x25crc(hdr[1:] + payload)
    crc.accumulate(struct.pack("B", ODOM.crc_extra))
    return hdr + payload + struct.pack("<H", crc.crc)


f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
small_f32 = st.floats(-2.0, 2.0, width=32)
field_values = st.tuples(
    st.integers(0, 2**64 - 1),
    st.lists(st.one_of(f32, small_f32), min_size=13, max_size=13),     # x..z, q, velocities, rates
    st.lists(f32, min_size=42, max_size=42),                           # covariances
    st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.integers(-128, 127))
raw_payload = st.binary(min_size=0, max_size=PAYLOAD.size)


def decode(buf: bytes):
    mav = new_mav(1, 191)
    out = mav.parse_buffer(buf) or []
    return [m for m in out if m.get_type() == "ODOMETRY"]


def payload_of(v) -> bytes:
    t, main, cov, frame_id, child, reset, est, quality = v
    return PAYLOAD.pack(t, *main, *cov, frame_id, child, reset, est, quality)


LIMITS = OdometryLimits()


def check_one(m, last_t, last_reset):
    r = check_odometry(m, last_t, last_reset, LIMITS, 1_000_000)
    if r is None:
        eta, nu = odometry_state(m)
        assert np.isfinite(eta).all() and np.isfinite(nu).all()
    else:
        assert reason_key(r) in REJECT_REASONS
    return r


@settings(settings.get_profile(PROFILE))
@given(st.one_of(field_values.map(payload_of), raw_payload), st.one_of(st.none(), st.integers(0, 2**64 - 1)),
       st.integers(0, 255))
def test_fuzz_odometry_decode_and_checks(payload, last_t, last_reset):
    msgs = decode(frame(payload))
    assert len(msgs) == 1                                  # a valid frame always decodes (short payloads padded)
    check_one(msgs[0], last_t, last_reset if last_t is not None else None)


@settings(settings.get_profile(PROFILE), max_examples=SLOW)
@given(st.lists(st.tuples(st.one_of(field_values.map(payload_of), raw_payload,
                                    st.tuples(st.integers(0, 10**7), st.integers(0, 3)).map(
                                        lambda a: odometry(a[0], [1, 2, 3, 0.1, 0.2, 0.3], [0.1] * 6,
                                                           reset_counter=a[1]).pack(new_mav(1, 197))[10:-2])),
                          st.floats(0.0, 0.05)), min_size=1, max_size=40),
       st.booleans())
def test_fuzz_odometry_input_sequences(seq, lockstep):
    """The real `OdometryInput`: any sequence (sane ones mixed in) never raises, its state stays finite."""
    od = OdometryInput(LIMITS, 0.2, 1_000_000, lockstep, insane_trip_count=2, insane_window_s=0.1)
    now = 100.0
    for payload, dt in seq:
        now += dt
        for m in decode(frame(payload)):
            accepted, insane = od.on_message(m, now, backlog=dt == 0.0)
            assert not (accepted and insane)
            if accepted:
                eta, nu = od.state()
                assert np.isfinite(eta).all() and np.isfinite(nu).all()
        f = od.fault(now)
        assert f is None or isinstance(f, FaultReport)
        assert math.isfinite(od.last_rx) or od.last is None


# ---- configuration: arbitrary bytes, and valid configurations with arbitrary values put in ---------------------

@settings(settings.get_profile(PROFILE), max_examples=SLOW)
@given(st.one_of(st.binary(max_size=2000),
                 st.text(max_size=400).map(lambda s: s.encode("utf-8")),
                 st.text(max_size=200).map(lambda s: s.encode("utf-16"))))
def test_fuzz_config_bytes_only_config_errors(raw):
    try:
        d = parse_config_bytes(raw, "fuzz.toml")
    except ConfigError as e:
        assert "\n" not in one_line(e)
        return
    try:
        config_from_dict(d, "fuzz.toml")
    except ConfigError:
        pass


toml_scalars = st.one_of(st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True),
                         st.text(max_size=20), st.sampled_from(["odin", "blf", "wall", "lockstep", "", "can"]))
def _nested(inner):
    return st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=3)


toml_values = st.recursive(toml_scalars, _nested, max_leaves=8)
BASE = base_config()
PATHS = sorted({(k,) for k in BASE} | {(k, j) for k, v in BASE.items() if isinstance(v, dict) for j in v}
               | {("safety", "insane_trip_count"), ("safety", "insane_window_s"), ("links", "open_retry_s"),
                  ("output",), ("can",), ("controller", "a"), ("controller", "blf")})


def _put(d: dict, path: tuple, value) -> dict:
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    cur = d
    for p in path[:-1]:
        if not isinstance(cur.get(p), dict):
            cur[p] = {}
        cur[p] = dict(cur[p])
        cur = cur[p]
    cur[path[-1]] = value
    return d


def _all_numbers_finite(obj, seen=None) -> bool:
    import dataclasses
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, (list, tuple)):
        return all(_all_numbers_finite(x) for x in obj)
    if isinstance(obj, dict):
        return all(_all_numbers_finite(x) for x in obj.values())
    if dataclasses.is_dataclass(obj):
        return all(_all_numbers_finite(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    return True


@settings(settings.get_profile(PROFILE))
@given(st.lists(st.tuples(st.sampled_from(PATHS), toml_values), min_size=1, max_size=3))
@example([(("boundaries", "rho_inf1"), -1)])          # found by this test: was a ValueError traceback, exit 1
@example([(("arming",), {"\n": False})])               # found by this test: a two-line error message
def test_fuzz_config_values_only_config_errors(edits):
    d = BASE
    for path, value in edits:
        d = _put(d, path, value)
    try:
        cfg = config_from_dict(d, "fuzz")
    except ConfigError as e:
        assert str(e) and "\n" not in one_line(e)      # what rtd prints: one line
        return
    for section in (cfg.links, cfg.loop, cfg.safety, cfg.arming, cfg.telemetry, cfg.log, cfg.boundaries):
        assert _all_numbers_finite(section)
