""".tlog writing (daemon.tlog, the links' tap) and reading (analysis.tlog, analysis.plot.plot_tlog, rtctl plot).

No timing assertions; sockets only on 127.0.0.1 with ephemeral ports; every loop bounded."""
from __future__ import annotations

import math
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from analysis.tlog import read_frames, read_funnel
from daemon.tlog import TlogWriter, tlog_path
from wire import telemetry
from wire.mavlink import M, Link, heartbeat, new_mav


def hb(i=0):
    return heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, i, M.MAV_STATE_ACTIVE)


def test_records_are_pymavlink_tlog(tmp_path):
    """8-byte big-endian microseconds + the raw frame, read back by pymavlink's own .tlog reader."""
    from pymavlink import mavutil
    t = [1_700_000_000.0]
    w = TlogWriter(tmp_path / "a.tlog", clock=lambda: t[0])
    mav = new_mav(1, 191)
    frames = []
    for i in range(5):
        t[0] += 0.25
        frames.append(hb(i).pack(mav))
        w.record(frames[-1])
    w.close()
    data = (tmp_path / "a.tlog").read_bytes()
    assert data[:8] == struct.pack(">Q", int(1_700_000_000.25 * 1e6)) and data[8:8 + len(frames[0])] == frames[0]
    assert len(data) == sum(8 + len(f) for f in frames)
    conn = mavutil.mavlink_connection(str(tmp_path / "a.tlog"))
    got = []
    for _ in range(10):
        m = conn.recv_match(type="HEARTBEAT")
        if m is None:
            break
        got.append((m.custom_mode, round(m._timestamp, 3)))
    assert got == [(i, round(1_700_000_000.0 + 0.25 * (i + 1), 3)) for i in range(5)]
    assert w.counters() == {"frames": 5, "dropped": 0, "write_errors": 0, "segments": 1}


def test_rotation_by_size(tmp_path):
    w = TlogWriter(tmp_path / "r.tlog", max_bytes=200)
    mav = new_mav(1, 191)
    n = 40
    for i in range(n):
        w.record(hb(i).pack(mav))
    w.close()
    segs = sorted(tmp_path.glob("r-*.tlog"))
    assert len(segs) > 2 and not (tmp_path / "r.tlog").exists() and segs[0].name == "r-0001.tlog"
    got = [m.custom_mode for s in segs for _, m in read_frames(s)]
    assert got == list(range(n))                       # nothing lost or duplicated across segments
    assert all(s.stat().st_size < 200 + 8 + 30 for s in segs)


class _Blocked(TlogWriter):
    """A writer whose disk hangs until `go` is set."""
    go = threading.Event()

    def _write(self, batch):
        self.go.wait(10.0)
        super()._write(batch)


def test_full_queue_drops_and_counts_never_blocks(tmp_path):
    w = _Blocked(tmp_path / "d.tlog", queue_max=4)
    mav = new_mav(1, 191)
    for i in range(20):
        w.record(hb(i).pack(mav))            # the hot path: never waits
    dropped = w.dropped
    _Blocked.go.set()
    w.close()
    assert dropped >= 20 - 4 - 1 and w.frames + w.dropped == 20 and w.counters()["dropped"] == dropped


def test_link_tap_records_both_directions(tmp_path):
    w = TlogWriter(tmp_path / "l.tlog")
    srv = Link("udpin:127.0.0.1:0", "gcs", 1, 191)
    cli = Link(f"udpout:127.0.0.1:{srv.local_address.rsplit(':', 1)[1]}", "client", 255, 190)
    w.attach([srv])
    try:
        srv.send(hb(1))                       # no peer yet: nothing goes out, nothing recorded
        cli.send(hb(2))
        end = time.monotonic() + 5.0
        got = []
        while not got and time.monotonic() < end:
            got = srv.read()
            time.sleep(0.002)
        srv.send(hb(3))
    finally:
        w.close()
        srv.close()
        cli.close()
    seen = [(m.get_srcSystem(), m.custom_mode) for _, m in read_frames(tmp_path / "l.tlog")]
    assert seen == [(255, 2), (1, 3)]


def test_tlog_path_is_next_to_the_per_tick_log():
    assert tlog_path("/var/lib/rtd/ticks.npz") == Path("/var/lib/rtd/ticks.tlog")


# ---- reading rtd's telemetry back ------------------------------------------------------------------------------

def _telemetry_tlog(path: Path, n: int = 40, rearm_at: int | None = None):
    """A .tlog of rtd telemetry: mode 1, a shrinking outer radius, one breach at row 10; rows repeated."""
    F = telemetry.INDEX
    w = TlogWriter(path, clock=lambda: 1.7e9)
    mav = new_mav(1, 191)
    w.record(hb().pack(mav))
    expect = []
    for i in range(n):
        v = [math.nan] * len(telemetry.FIELDS)
        ti = 0.1 * (i - rearm_at if rearm_at is not None and i >= rearm_at else i)
        ro = 0.5 + 2.5 * math.exp(-0.1 * ti)
        d = ro + 0.1 if i == 10 else 0.3 + 0.01 * i
        v[F["t"]], v[F["mode"]], v[F["dist"]], v[F["r_inner"]], v[F["r_outer"]] = ti, 1, d, 0.3 - 0.01, ro
        v[F["yaw_err"]], v[F["yaw_bound"]] = 0.01, 0.4
        # margins follow from these (wire.telemetry.DERIVED): r_out - d, d - 0.29, 0.4 - 0.01
        reps = 2 if i % 5 == 0 else 1                   # telemetry faster than ticks: same t twice
        for _ in range(reps):
            for m in telemetry.build(v, int(ti * 1e6), int(ti * 1e3), [0.0] * 8):
                w.record(m.pack(mav))
        expect.append((ti, d))
    v = [math.nan] * len(telemetry.FIELDS)
    v[F["mode"]] = 0                                          # disarmed period: not a row
    for m in telemetry.build(v, 0, 0, [0.0] * 8):
        w.record(m.pack(mav))
    w.close()
    return expect


def test_read_funnel_rows(tmp_path):
    expect = _telemetry_tlog(tmp_path / "t.tlog")
    log = read_funnel(tmp_path / "t.tlog")
    assert np.allclose(log["t"], [e[0] for e in expect]) and np.allclose(log["dist"], [e[1] for e in expect])
    assert log["boundary_breach"].tolist() == [1.0 if i == 10 else 0.0 for i in range(len(expect))]
    assert np.all(log["tlog_time"] == 1.7e9)


def test_read_funnel_keeps_the_longest_mission(tmp_path):
    _telemetry_tlog(tmp_path / "t.tlog", n=40, rearm_at=15)
    log = read_funnel(tmp_path / "t.tlog")
    assert len(log["t"]) == 25 and log["t"][0] == 0.0 and np.all(np.diff(log["t"]) > 0)


def test_read_frames_skips_garbage(tmp_path):
    mav = new_mav(1, 191)
    good = [hb(i).pack(mav) for i in range(3)]
    blob = struct.pack(">Q", 1) + good[0] + b"\x00garbage!" + struct.pack(">Q", 2) + good[1] + \
        struct.pack(">Q", 3) + good[2][:-3] + b"\x01\x02\x03"       # last one: bad CRC
    (tmp_path / "g.tlog").write_bytes(blob)
    assert [m.custom_mode for _, m in read_frames(tmp_path / "g.tlog")] == [0, 1]


def test_rtctl_plot_draws_the_funnel_figures_of_a_tlog(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from rtctl.cli import main as rtctl_main
    _telemetry_tlog(tmp_path / "run.tlog")
    assert rtctl_main(["plot", str(tmp_path / "run.tlog")]) == 0
    out = capsys.readouterr().out.split()
    assert [Path(p).name for p in out] == ["fig4_boundaries.png", "funnel.png"]
    assert all(Path(p).parent == tmp_path / "run-figures" and Path(p).stat().st_size > 10000 for p in out)
    # a .tlog without rtd's telemetry: a clear error, exit 1
    w = TlogWriter(tmp_path / "empty.tlog")
    w.record(hb().pack(new_mav(1, 191)))
    w.close()
    assert rtctl_main(["plot", str(tmp_path / "empty.tlog")]) == 1
    assert "nothing to plot" in capsys.readouterr().err
