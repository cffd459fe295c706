"""Real ground-station software against rtd: MAVProxy (the `dev` extra) driven through a pipe on its stdin
against `rt-sitl serve` (realtime) + `rtd` (wall clock), and pymavlink's mavlogdump.py on the demo's .tlog.

MAVProxy is started with ``--target-system 1 --target-component 191`` (rtd's identity), so its ``param``,
``arm throttle`` and ``disarm`` commands address rtd's component. Every process runs in its own session and
is killed by process group on teardown; every wait has a deadline."""
from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest

from daemon.params import PARAMS
from runtime.events import parse_kv_line
from sitl.demo import toml_dumps
from procs import PY, ROOT, env

pytest.importorskip("MAVProxy")
BIN = Path(sys.executable).parent


class MavProxy:
    """mavproxy.py with its stdin on a pipe: `cmd` sends a line, `expect` waits for an output line."""

    def __init__(self, url: str, cwd: Path, options: tuple = ("--no-state",)):
        exe = shutil.which("mavproxy.py", path=str(BIN)) or shutil.which("mavproxy.py")
        assert exe, "mavproxy.py not found (pip install -e .[dev])"
        self.p = subprocess.Popen([PY, exe, f"--master={url}", "--target-system=1", "--target-component=191",
                                   "--source-system=255", *options],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  cwd=str(cwd), env=env(), start_new_session=True)
        self.lines: list[str] = []
        self.q: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for raw in self.p.stdout:
            line = raw.decode(errors="replace").rstrip()
            self.lines.append(line)
            self.q.put(line)

    def cmd(self, line: str):
        self.lines.append(f">>> {line}")
        self.p.stdin.write((line + "\n").encode())
        self.p.stdin.flush()

    def expect(self, pattern: str, timeout: float = 10.0) -> re.Match | None:
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.q.get(timeout=0.1)
            except queue.Empty:
                if self.p.poll() is not None:
                    return None
                continue
            m = rx.search(line)
            if m:
                return m
        return None

    def count(self, pattern: str, since: int = 0) -> int:
        rx = re.compile(pattern)
        return sum(1 for ln in self.lines[since:] if rx.search(ln))

    def close(self):
        try:
            self.p.stdin.close()                  # EOF: MAVProxy's input loop stops
        except OSError:
            pass
        try:
            self.p.wait(5)
        except subprocess.TimeoutExpired:
            pass
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait(5)


def start_pair(procs, tmp: Path):
    sitl = procs([PY, "-m", "sitl.cli", "serve", "--scenario", "paper", "--url", "udpin:127.0.0.1:0",
                  "--mode", "realtime", "--duration", "120", "--ready", "--connect-timeout", "20"])
    ready = sitl.wait_out("READY ", 20.0)
    assert ready, "rt-sitl serve did not start:\n" + "\n".join(sitl.err[-20:])
    sport = int(json.loads(ready)["local"].rsplit(":", 1)[1])
    cfg = tomllib.loads((ROOT / "daemon" / "config" / "sitl.toml").read_text())
    cfg["links"].update(vehicle=f"udpout:127.0.0.1:{sport}", gcs="udpin:127.0.0.1:0")
    cfg["loop"]["clock"] = "wall"
    cfg["safety"]["freshness_timeout_s"] = 1.0
    # the plant drifts while MAVProxy fetches parameters: the arm would be refused as outside the funnels
    # (arming.check_funnel), which is not what this test is about
    cfg["arming"].update(auto_arm=False, arm_healthy_s=0.0, check_funnel=False)
    cfg["log"].update(path=str(tmp / "ticks.npz"), tlog=True)
    (tmp / "rtd.toml").write_text(toml_dumps(cfg))
    rtd = procs([PY, "-m", "daemon.main", "--config", str(tmp / "rtd.toml")])
    line = rtd.wait_err(r"event=link_open name=gcs", 20.0)
    assert line, "rtd did not start:\n" + "\n".join(rtd.err[-20:])
    return sitl, rtd, int(parse_kv_line(line)["local"].rsplit(":", 1)[1])


def test_mavproxy_lists_sets_arms_and_disarms_rtd(procs, tmp_path):
    sitl, rtd, gport = start_pair(procs, tmp_path)
    mp = MavProxy(f"udpout:127.0.0.1:{gport}", tmp_path)
    try:
        assert mp.expect(r"Detected vehicle 1:191", 20.0), "\n".join(mp.lines)
        # list: MAVProxy tries MAVLink FTP first (rtd NACKs it), then PARAM_REQUEST_LIST
        t0 = time.monotonic()
        mp.cmd("param fetch")
        m = mp.expect(r"Received (\d+) parameters", 20.0)
        fetch_s = time.monotonic() - t0
        assert m and int(m.group(1)) == len(PARAMS), "\n".join(mp.lines)
        assert "(ftp)" not in m.group(0)
        # set while disarmed: accepted, echoed, persisted
        mp.cmd("param set BLF_K1 0.4")
        assert mp.expect(r"rtd: BLF_K1 = 0\.4\b", 10.0), "\n".join(mp.lines)
        state = tmp_path / "rtd.params.json"
        assert json.loads(state.read_text())["params"] == {"controller.blf.k1": 0.4}
        mp.cmd("param show BLF_K1")
        assert mp.expect(r"BLF_K1\s+0\.4000000", 5.0), "\n".join(mp.lines)
        # arm rtd (its component: --target-component 191)
        mp.cmd("arm throttle")
        assert mp.expect(r"COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 10.0), "\n".join(mp.lines)
        assert rtd.wait_err(r"event=armed", 5.0)
        # set while armed: refused (PARAM_VALUE echoes 2.1, STATUSTEXT says why). MAVProxy re-sends a set
        # whose echo does not match 3 times, 1 s apart: wait for its retries to end before disarming, or a
        # retry arriving after the disarm would be (rightly) accepted.
        mark = len(mp.lines)
        mp.cmd("param set BLF_K2 2.5")
        assert mp.expect(r"BLF_K2 not set: rtd is armed", 10.0), "\n".join(mp.lines)
        def refused() -> int:
            return sum(1 for ln in list(rtd.err) if "event=param_refused name=BLF_K2" in ln)
        end = time.monotonic() + 8.0
        while time.monotonic() < end and refused() < 3:
            time.sleep(0.2)
        time.sleep(1.5)
        refusals = refused()
        assert 1 <= mp.count(r"BLF_K2 not set", mark) <= refusals <= 3
        assert json.loads(state.read_text())["params"] == {"controller.blf.k1": 0.4}
        # MAVProxy's `disarm` is for the autopilot: it sends target_component 0, a broadcast, which rtd ignores
        # (an autopilot disarm must not disarm rtd, issue 10); `long` addresses rtd's component (191)
        mp.cmd("disarm")
        assert not rtd.wait_err(r"event=disarmed", 2.0)
        mp.cmd("long COMPONENT_ARM_DISARM 0")
        assert mp.expect(r"COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 10.0), "\n".join(mp.lines)
        assert rtd.wait_err(r"event=disarmed", 5.0)
        mp.cmd("param fetch BLF_K2")
        assert mp.expect(r"BLF_K2 = 2\.09999", 10.0), "\n".join(mp.lines)
    finally:
        mp.close()
        (tmp_path / "mavproxy-transcript.txt").write_text("\n".join(mp.lines) + "\n")
    assert rtd.terminate() == 0
    stopped = parse_kv_line(rtd.err_match(r"event=stopped"))
    assert int(stopped["params.sets_accepted"]) == 1 and int(stopped["params.sets_refused"]) == refusals
    assert int(stopped["params.ftp_nacks"]) >= 1 and int(stopped["tlog.dropped"]) == 0
    print(f"\nMAVProxy: {len(PARAMS)} parameters in {fetch_s:.2f} s (FTP NACKed, {refusals} refused set(s) "
          f"while armed); transcript {tmp_path / 'mavproxy-transcript.txt'}")


def test_mavlogdump_reads_the_demo_tlog_and_rtctl_plots_it(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([PY, "-m", "sitl.cli", "demo", "--out", str(out), "--duration", "8", "--no-plot"],
                       capture_output=True, text=True, timeout=120, env=env(), cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    tlog = out / "daemon-log.tlog"
    exe = shutil.which("mavlogdump.py", path=str(BIN)) or shutil.which("mavlogdump.py")
    assert exe, "mavlogdump.py (pymavlink) not found"
    d = subprocess.run([PY, exe, "--types", "ODOMETRY,HIL_ACTUATOR_CONTROLS,DEBUG_FLOAT_ARRAY,HEARTBEAT",
                        str(tlog)], capture_output=True, text=True, timeout=60, env=env())
    assert d.returncode == 0, d.stderr[-2000:]
    counts: dict[str, int] = {}
    for line in d.stdout.splitlines():
        m = re.match(r"\S+ \S+: (\w+) \{", line)
        if m:
            counts[m.group(1)] = counts.get(m.group(1), 0) + 1
    s = json.loads((out / "summary.json").read_text())
    stats = json.loads((out / "rtd-stats.json").read_text())
    assert stats["tlog"]["dropped"] == 0 and stats["tlog"]["write_errors"] == 0
    # every ODOMETRY rtd received and every command it sent is in the log, both directions of the link
    assert counts["ODOMETRY"] == stats["odom_rx"] + sum(stats["rejected"].values())
    assert counts["HIL_ACTUATOR_CONTROLS"] == stats["outputs"]["mavlink"]["sent"] >= s["ticks"]
    assert counts["DEBUG_FLOAT_ARRAY"] >= 2
    assert counts["HEARTBEAT"] >= 1
    p = subprocess.run([PY, "-m", "rtctl.cli", "plot", str(tlog)], capture_output=True, text=True, timeout=120,
                       env=env(), cwd=str(ROOT))
    assert p.returncode == 0, p.stderr
    assert [Path(x).name for x in p.stdout.split()] == ["fig4_boundaries.png", "funnel.png"]
