"""The lean codec (wire/fastlink.py) on rtd's hot path changes nothing rtd receives or sends.

* UDP links: the same datagrams (good ODOMETRY of random values, truncated payloads, bad CRC, cut frames,
  two frames in one datagram, other messages, a foreign peer) read by a link with the lean decode and by one
  without give the same messages (every field rtd reads), the same counters, the same peer lock and the
  same .tlog frames, byte for byte;
* MavlinkOutput / RcOverrideOutput: the frames written and tapped with and without the lean encode are
  byte-identical over random inputs and a seq wrap;
* a signing link never takes the fast path (neither way), and its frames stay signed.
"""
from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from daemon.outputs import MavlinkOutput, RcOverrideOutput
from wire import ardupilot as ap
from wire import mavlink as wm
from wire.mavlink import M, UdpInLink, UdpOutLink, heartbeat, new_mav, odometry
from wire.signing import SignedMAVLink, SigningState

FIELDS = ("time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed", "frame_id",
          "child_frame_id", "reset_counter", "estimator_type", "quality")
KEY = bytes(range(32))


def _view(m):
    """What rtd reads of a message (wire.odometry, daemon.loop): type, id, source, seq, the ODOMETRY fields."""
    v = [m.get_type(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq()]
    if m.get_msgId() == M.MAVLINK_MSG_ID_ODOMETRY:
        for f in FIELDS:
            x = getattr(m, f)
            v.append(tuple(float(e) for e in x) if f == "q" else x)
    return v


def _same(a, b):
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _datagrams(rng, n=120):
    """(datagram, from_foreign_socket) in send order: rtd's input on a bad day."""
    tx = new_mav(1, wm.MAV_COMP_ID_VIO)
    out = []
    for k in range(n):
        eta = rng.normal(0, 3, 6)
        nu = rng.normal(0, 0.5, 6)
        if k % 7 == 3:
            nu[:] = 0.0                                   # trailing zeros: a truncated payload
        msg = odometry(10_000 * (k + 1), eta, nu, reset_counter=int(rng.integers(0, 3)),
                       quality=int(rng.integers(-1, 101)))
        frame = msg.pack(tx)
        tx.seq = (tx.seq + 1) % 256
        kind = k % 10
        if kind == 1:
            frame = frame[:-1] + bytes([frame[-1] ^ 0xFF])          # bad CRC
        elif kind == 2:
            frame = frame[:40]                                       # cut
        elif kind == 4:
            hb = heartbeat(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_GENERIC, 0, 0, M.MAV_STATE_ACTIVE).pack(tx)
            tx.seq = (tx.seq + 1) % 256
            frame = frame + hb                                       # two frames in one datagram
        elif kind == 6:
            frame = b"\x00garbage" + frame                           # junk in front
        out.append((frame, kind == 8))                               # kind 8: a foreign peer sends it
    return out


def _read_all(link, want_datagrams, budget_s=10.0):
    got, end = [], time.monotonic() + budget_s
    for _ in range(10_000):
        if link.rx_datagrams >= want_datagrams or time.monotonic() > end:
            break
        wm.wait_readable([link], 0.05)
        got.extend(link.read(64, 0.01))
    return got


def _receiver(lean):
    lk = UdpInLink("udpin:127.0.0.1:0", "vehicle", 1, 191, lock_peer=True)
    lk.lean_codec = lean
    tapped = []
    lk.tap = tapped.append
    return lk, tapped


def test_udp_link_receives_the_same_with_and_without_the_lean_decode():
    data = _datagrams(np.random.default_rng(13))
    links = {lean: _receiver(lean) for lean in (True, False)}
    src, foreign = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        src.bind(("127.0.0.1", 0))
        foreign.bind(("127.0.0.1", 0))
        for lean, (lk, _) in links.items():
            port = int(lk.local_address.rsplit(":", 1)[1])
            for frame, from_foreign in data:
                (foreign if from_foreign else src).sendto(frame, ("127.0.0.1", port))
        got = {lean: _read_all(lk, len(data)) for lean, (lk, _) in links.items()}
        lean, plain = links[True][0], links[False][0]
        assert lean.rx_datagrams == plain.rx_datagrams == len(data)
        assert len(got[True]) == len(got[False]) > 0
        for a, b in zip(got[True], got[False]):
            va, vb = _view(a), _view(b)
            assert len(va) == len(vb) and all(_same(x, y) for x, y in zip(va, vb)), (va, vb)
        assert links[True][1] == links[False][1]                      # the .tlog frames, byte for byte
        assert lean.rx_errors == plain.rx_errors and lean.rx_errors.get("bad_crc") and lean.peer_rejected
        assert lean.rx_msgs == plain.rx_msgs
        assert lean.locked_peer == plain.locked_peer == src.getsockname()
        # the fast path was taken for every datagram that is one good ODOMETRY (kinds 0, 3, 5, 7, 9); never
        # with it off
        assert lean.rx_lean == len(data) // 2 and plain.rx_lean == 0
    finally:
        src.close()
        foreign.close()
        for lk, _ in links.values():
            lk.close()


def test_signing_link_never_takes_the_lean_decode(monkeypatch):
    calls = []
    real = wm.fastlink.decode_odometry
    monkeypatch.setattr(wm.fastlink, "decode_odometry", lambda data: calls.append(1) or real(data))
    rx = UdpInLink("udpin:127.0.0.1:0", "vehicle", 1, 191, signing=SigningState(KEY, 0))
    src = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        port = int(rx.local_address.rsplit(":", 1)[1])
        unsigned = new_mav(1, 197)
        signed = SignedMAVLink(SigningState(KEY, 0), None, srcSystem=1, srcComponent=197)
        for k in range(4):
            for mav in (unsigned, signed):
                src.sendto(odometry(1000 * (k + 1), np.zeros(6), np.zeros(6)).pack(mav), ("127.0.0.1", port))
                mav.seq = (mav.seq + 1) % 256
        got = _read_all(rx, 8)
        assert rx.rx_datagrams == 8
        assert len(got) == 4 and all(m.get_signed() for m in got)     # pymavlink verified each one
        assert rx.rx_errors.get("unsigned") == 4                       # the unsigned ODOMETRY refused
        assert calls == [] and rx.rx_lean == 0
    finally:
        src.close()
        rx.close()


class CaptureLink(UdpOutLink):
    """A real udpout link (pack, seq, tap as shipped) whose socket writes are captured."""

    def __init__(self, lean, signing=None):
        super().__init__("udpout:127.0.0.1:9", "vehicle", 1, 191, signing=signing)
        self.lean_codec = lean
        self.frames, self.tapped = [], []
        self.tap = self.tapped.append

    def write(self, buf):
        self.frames.append(bytes(buf))
        self.tx_msgs += 1
        return True


def _commands(rng, n):
    for k in range(n):
        size = (8, 6, 16, 3)[k % 4]
        u = rng.uniform(-1, 1, size)
        if k % 5 == 0:
            u[-2:] = 0.0
        yield (u if k % 3 else [float(v) for v in u]), 20_000 * k + int(rng.integers(0, 10)), bool(k % 2)


def test_mavlink_output_frames_byte_identical_with_and_without_the_lean_encode():
    links = {lean: CaptureLink(lean) for lean in (True, False)}
    outs = {lean: MavlinkOutput(lk, lockstep=True) for lean, lk in links.items()}
    rng = {lean: np.random.default_rng(7) for lean in links}
    for lean in links:
        for u, t, armed in _commands(rng[lean], 300):                 # > 256: the seq wraps
            assert outs[lean].send(u, t, armed)
    a, b = links[True], links[False]
    assert a.frames == b.frames and len(a.frames) == 300
    assert a.tapped == b.tapped == a.frames
    assert a.mav.seq == b.mav.seq == 300 % 256
    assert outs[True].lean == 300 and outs[False].lean == 0
    m = new_mav(0, 0).parse_buffer(a.frames[5])[0]
    assert m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.get_seq() == 5


def test_mavlink_output_on_a_signing_link_sends_signed_frames_by_pymavlink():
    lk = CaptureLink(True, signing=SigningState(KEY, 0))
    out = MavlinkOutput(lk, lockstep=True)
    for k in range(3):
        out.send(np.full(8, 0.25), 1000 * k, True)
    assert out.lean == 0 and not lk.lean_send
    rx = SignedMAVLink(SigningState(KEY, 1), None, srcSystem=1, srcComponent=1)
    got = [m for f in lk.frames for m in (rx.parse_buffer(f) or []) if m.get_type() != "BAD_DATA"]
    assert all(f[2] & 0x01 for f in lk.frames)                        # incompat flag: signed
    assert [m.get_type() for m in got] == ["HIL_ACTUATOR_CONTROLS"] * 3 and all(m.get_signed() for m in got)


class Session:
    target = (1, 1)

    def armed(self, now):
        return True


def test_rc_override_frames_byte_identical_with_and_without_the_lean_encode():
    def curve(thrust):
        return 1500 + 8.0 * np.asarray(thrust)

    frames = {}
    for lean in (True, False):
        lk = CaptureLink(lean)
        o = RcOverrideOutput(lk, Session(), range(9, 17), 255, 190, 50.0, 40.0, curve)
        o.mode = lambda: None
        rng = np.random.default_rng(3)
        for k in range(270):
            o.send(rng.uniform(-1, 1, 8), k, bool(k % 3))
        o.close()                                                     # the release frames too
        frames[lean] = (lk.frames, o.lean, o.mav.seq)
    assert frames[True][0] == frames[False][0] and len(frames[True][0]) == 273
    assert frames[True][1] == 273 and frames[False][1] == 0 and frames[True][2] == frames[False][2]
    m = new_mav(0, 0).parse_buffer(frames[True][0][-1])[0]
    assert m.get_srcSystem() == 255 and m.chan9_raw == ap.UINT16_MAX - 1


@pytest.mark.parametrize("mode, want", [("off", "0"), ("auto", None), ("on", None)])
def test_serve_jit_selection_sets_rt_jit_for_the_sitl_only(mode, want):
    import importlib.util

    from sitl.cli import select_jit

    env = {}
    have = importlib.util.find_spec("numba") is not None
    assert select_jit(mode, env) == (mode != "off" and have)
    assert env["RT_JIT"] == (want or ("1" if have else "0"))


def test_child_env_never_passes_rt_jit_to_rtd(monkeypatch, tmp_path):
    from runtime.procs import child_env

    monkeypatch.setenv("RT_JIT", "1")
    assert "RT_JIT" not in child_env(tmp_path)


def test_serve_jit_on_without_compilation_is_refused():
    from sitl.scenario import load_scenario
    from sitl.serve import plant_mode
    from vehicle.jit import JIT_ENABLED
    from vehicle.params import ConfigError

    sc = load_scenario("paper")
    if JIT_ENABLED:
        with pytest.raises(ConfigError, match="^jit: 'off'"):
            plant_mode("off", sc)
    else:
        with pytest.raises(ConfigError, match="^jit: 'on'"):
            plant_mode("on", sc)
        assert plant_mode("off", sc) is False


@pytest.mark.parametrize("key, value", [("codec", "struct"), ("law_impl", "numba"), ("codec", 1)])
def test_loop_codec_and_law_impl_are_validated_naming_the_key(key, value):
    import tomllib
    from pathlib import Path

    from daemon.config import config_from_dict
    from vehicle.params import ConfigError

    d = tomllib.loads((Path(__file__).resolve().parents[2] / "daemon" / "config" / "sitl.toml").read_text())
    d.setdefault("loop", {})[key] = value
    with pytest.raises(ConfigError, match=f"^loop.{key}"):
        config_from_dict(d)


def test_loop_codec_and_law_impl_select_the_links_codec_and_the_law():
    import tomllib
    from pathlib import Path

    from daemon.assemble import open_link
    from daemon.config import config_from_dict
    from tracking.blf import BlfController
    from tracking.blf_float import BlfFloatController

    d = tomllib.loads((Path(__file__).resolve().parents[2] / "daemon" / "config" / "sitl.toml").read_text())
    d["links"] = dict(d.get("links", {}), vehicle="udpin:127.0.0.1:0", gcs="")
    shipped = config_from_dict(d)
    d["loop"] = dict(d.get("loop", {}), codec="pymavlink", law_impl="reference")
    before = config_from_dict(d)
    assert isinstance(shipped.make_controller(), BlfFloatController)
    assert isinstance(before.make_controller(), BlfController)
    for cfg, lean in ((shipped, True), (before, False)):
        lk = open_link(cfg, "vehicle")
        try:
            assert lk.lean_codec is lean and lk.lean_send is lean
        finally:
            lk.close()
