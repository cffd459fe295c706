"""Issue 15 (hardening), the process items: exit on SIGTERM with a full stderr pipe (4), links that cannot be
opened at start (5), one rtd per vehicle link / CAN bus (9), no orphans when a tool that started children
is stopped (14).

Real rtd / rt-sitl processes on 127.0.0.1, each in its own session, every wait bounded."""
from __future__ import annotations

import fcntl
import os
import select
import signal
import socket
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from daemon.instance import InstanceBusy, InstanceLocks, can_key, link_key
from runtime.events import parse_kv_line
from sitl.demo import toml_dumps
from wire.mavlink import Link, command_long_arm
from procs import PY, ROOT, env

F_SETPIPE_SZ = 1031


def cfg(vehicle: str, gcs: str = "udpin:127.0.0.1:0", **sections) -> dict:
    d = {"vehicle": "odin", "links": {"vehicle": vehicle, "gcs": gcs},
         "loop": {"rate_hz": 100.0, "clock": "lockstep"}, "log": {"format": "kv"},
         "controller": {"type": "blf"}, "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0}}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return d


def write(tmp_path: Path, d: dict, name="rtd.toml") -> Path:
    p = tmp_path / name
    p.write_text(toml_dumps(d))
    return p


def free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def alive(pid: int) -> bool:
    """The process exists and is no zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def wait_gone(pids, timeout: float) -> list[int]:
    end = time.monotonic() + timeout
    left = list(pids)
    while left and time.monotonic() < end:
        left = [p for p in left if alive(p)]
        time.sleep(0.05)
    return [p for p in left if alive(p)]


# ---- 4: SIGTERM with a stderr pipe nobody reads --------------------------------------------------------------

def test_sigterm_exit_is_bounded_with_a_full_stderr_pipe(tmp_path):
    p = write(tmp_path, cfg(f"udpout:127.0.0.1:{free_port()}"))
    r, w = os.pipe()
    try:
        fcntl.fcntl(r, F_SETPIPE_SZ, 4096)            # a small pipe fills with a few dozen event lines
    except OSError:
        pass
    pr = subprocess.Popen([PY, "-m", "daemon.main", "--config", str(p)], stdout=subprocess.DEVNULL, stderr=w,
                          stdin=subprocess.DEVNULL, env=env(), cwd=ROOT, start_new_session=True)
    os.close(w)
    gcs = None
    try:
        buf, end = b"", time.monotonic() + 20.0
        while b"name=gcs" not in buf and time.monotonic() < end and pr.poll() is None:
            if select.select([r], [], [], 0.2)[0]:
                buf += os.read(r, 65536)
        line = next(ln for ln in buf.decode().splitlines() if "name=gcs" in ln)
        gcs = Link(f"udpout:127.0.0.1:{parse_kv_line(line)['local'].rsplit(':', 1)[1]}", "gcs", 255, 190)
        size = fcntl.fcntl(r, 1032)                   # F_GETPIPE_SZ
        # every arm request is refused (no odometry): 2 event lines each; nobody reads them any more
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            for _ in range(50):
                gcs.send(command_long_arm(True))
            time.sleep(0.02)
            pending = int.from_bytes(fcntl.ioctl(r, termios.FIONREAD, b"\0\0\0\0"), sys.byteorder)
            if pending >= size - 512:
                break
        assert pending >= size - 512, f"stderr pipe not full ({pending} of {size} bytes)"
        time.sleep(0.2)                               # the writer thread is now blocked in its write
        t0 = time.monotonic()
        pr.send_signal(signal.SIGTERM)
        try:
            rc = pr.wait(8.0)
        except subprocess.TimeoutExpired:
            rc = None
        assert rc == 0, f"rtd did not exit within 8 s of SIGTERM with its stderr full (rc {rc})"
        print(f"exit {time.monotonic() - t0:.2f} s after SIGTERM with {pending} bytes pending on stderr")
    finally:
        if gcs is not None:
            gcs.close()
        if pr.poll() is None:
            os.killpg(pr.pid, signal.SIGKILL)
            pr.wait(5)
        os.close(r)


# ---- 5: links that cannot be opened at start --------------------------------------------------------------------

def test_late_tcp_autopilot_is_retried_reported_then_used(procs, tmp_path):
    port = free_port(socket.SOCK_STREAM)              # nothing listens yet: connection refused
    watch = Link("udpin:127.0.0.1:0", "watch", 255, 190)     # rtd's GCS link is udpout to this
    srv = None
    try:
        wport = int(watch.local_address.rsplit(":", 1)[1])
        p = write(tmp_path, cfg(f"tcp:127.0.0.1:{port}", f"udpout:127.0.0.1:{wport}",
                                links={"open_retry_s": 60.0}))
        rtd = procs([PY, "-m", "daemon.main", "--config", str(p)])
        line = rtd.wait_err(r"event=link_unavailable", 20.0)
        assert line and parse_kv_line(line)["key"] == "links.vehicle", rtd.err_lines[-10:]
        text, end = "", time.monotonic() + 10.0
        while "cannot open" not in text and time.monotonic() < end:     # STATUSTEXT on the link that is up
            if select.select([watch], [], [], 0.2)[0]:
                for m in watch.read():
                    if m.get_type() == "STATUSTEXT":          # chunks of 50 characters, in order
                        text += (m.text if isinstance(m.text, str) else m.text.decode(errors="replace")).rstrip("\0")
        assert "links.vehicle cannot open" in text
        assert rtd.poll() is None                     # still waiting, not exited
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)    # the autopilot comes up
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", port))
        srv.listen(1)
        assert rtd.wait_err(r"event=link_open name=vehicle", 20.0), rtd.err_lines[-10:]
        assert rtd.err_match(r"event=link_available")
        assert rtd.terminate(10.0) == 0
    finally:
        watch.close()
        if srv is not None:
            srv.close()


def test_link_that_never_opens_exits_3_config_error_still_2(procs, tmp_path):
    port = free_port(socket.SOCK_STREAM)
    p = write(tmp_path, cfg(f"tcp:127.0.0.1:{port}", "", links={"open_retry_s": 1.0}))
    rtd = procs([PY, "-m", "daemon.main", "--config", str(p)])
    try:
        rc = rtd.p.wait(30.0)
    except subprocess.TimeoutExpired:
        rc = None
    assert rc == 3, (rc, rtd.err_lines[-10:])
    assert rtd.err_match(r"event=giving_up") and rtd.err_match(r"rtd: links.vehicle: cannot open")
    bad = write(tmp_path, cfg(f"tcp:127.0.0.1:{port}", "", links={"open_retry_s": -1.0}), "bad.toml")
    r = subprocess.run([PY, "-m", "daemon.main", "--config", str(bad)], capture_output=True, text=True,
                       env=env(), cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "links.open_retry_s" in r.stderr and "Traceback" not in r.stderr


def test_systemd_unit_restarts_exit_3_not_exit_2():
    unit = (ROOT / "daemon" / "systemd" / "rtd.service").read_text()
    keys = {}
    for ln in unit.splitlines():
        k, sep, v = ln.partition("=")
        if sep and not ln.lstrip().startswith("#"):
            keys[k.strip()] = v.strip()
    assert keys["Restart"] in ("on-failure", "always")       # exit 3 (device unavailable) is restarted
    assert keys["RestartPreventExitStatus"].split() == ["2"]  # configuration error / second instance: not
    assert keys["StartLimitIntervalSec"] == "0"              # a late device never exhausts the start limit
    assert keys.get("RuntimeDirectory") == "rtd"              # the run directory of the instance locks


def test_can_adapter_missing_at_start_is_retried_and_its_bus_locked(procs, tmp_path):
    port = free_port(socket.SOCK_STREAM)                      # no slcan adapter there
    d = cfg(f"udpout:127.0.0.1:{free_port()}")
    d["output"] = "can"
    d["can"] = {"interface": "slcan", "channel": f"socket://127.0.0.1:{port}", "sleep_after_open": 0.0,
                "reopen_interval_s": 0.2}
    rtd = procs([PY, "-m", "daemon.main", "--config", str(write(tmp_path, d))])
    line = rtd.wait_err(r"event=can_open", 20.0)
    assert line and parse_kv_line(line)["link_ok"] == "false", rtd.err_lines[-10:]
    time.sleep(1.0)                                            # several reopen attempts
    assert rtd.poll() is None, rtd.err_lines[-10:]             # retried, not exited
    # item 9 for CAN: a second rtd on another vehicle link but the same CAN bus is refused
    d2 = dict(d, links={"vehicle": f"udpout:127.0.0.1:{free_port()}", "gcs": ""})
    second = procs([PY, "-m", "daemon.main", "--config", str(write(tmp_path, d2, "rtd2.toml"))])
    assert second.p.wait(20.0) == 2
    msg = second.err_match(r"already driven by")
    assert msg and "can.channel" in msg and f"pid {rtd.pid}" in msg, second.err_lines[-5:]
    assert rtd.terminate(10.0) == 0


# ---- 9: one rtd per vehicle link and per CAN bus ------------------------------------------------------------------

def test_second_rtd_on_the_same_vehicle_link_exits_2_naming_the_first(procs, tmp_path):
    vport = free_port()
    p = write(tmp_path, cfg(f"udpout:127.0.0.1:{vport}"))
    first = procs([PY, "-m", "daemon.main", "--config", str(p)])
    assert first.wait_err(r"event=link_open name=vehicle", 20.0), first.err_lines[-10:]
    p2 = write(tmp_path, cfg(f"udpout:localhost:{vport}"), "rtd2.toml")    # same link, spelt differently
    second = procs([PY, "-m", "daemon.main", "--config", str(p2)])
    try:
        rc = second.p.wait(20.0)
    except subprocess.TimeoutExpired:
        rc = None
    assert rc == 2, second.err_lines[-10:]
    msg = second.err_match(r"already driven by")
    assert msg and f"pid {first.pid}" in msg and "links.vehicle" in msg, second.err_lines[-5:]
    assert not second.err_match(r"event=link_open")            # it opened nothing
    assert first.poll() is None
    assert first.terminate(10.0) == 0
    third = procs([PY, "-m", "daemon.main", "--config", str(p2)])   # the lock went with the first
    assert third.wait_err(r"event=link_open name=vehicle", 20.0), third.err_lines[-10:]
    assert third.terminate(10.0) == 0


def test_instance_keys_and_locks(tmp_path):
    dev = tmp_path / "ttyACM0"
    dev.write_text("")
    alias = tmp_path / "by-id-adapter"
    alias.symlink_to(dev)
    assert link_key(str(alias)) == link_key(f"{dev},57600") == f"serial:{dev}"
    assert link_key("udpin:127.0.0.1:0") is None
    assert link_key("udpout:LOCALHOST:14560") == link_key("udpout:127.0.0.1:14560")
    assert can_key({"interface": "slcan", "channel": str(alias)}) == f"slcan:{dev}"
    keys = [("can.channel", "can " + can_key({"interface": "socketcan", "channel": "can0"}))]
    a = InstanceLocks(tmp_path / "run").acquire(keys)
    try:
        with pytest.raises(InstanceBusy) as e:
            InstanceLocks(tmp_path / "run").acquire(keys)
        assert e.value.pid == os.getpid() and "can.channel" in str(e.value)
    finally:
        a.release()
    InstanceLocks(tmp_path / "run").acquire(keys).release()    # released: free again


# ---- 14: stopping a tool that started children leaves none behind ----------------------------------------------

DEMO_PIDS = r"rt-sitl demo: rtd pid (\d+), SITL pid (\d+)"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_stopping_the_demo_stops_its_children(procs, tmp_path, sig):
    import re
    demo = procs([PY, "-m", "sitl.cli", "demo", "--out", str(tmp_path / "demo"), "--duration", "600",
                  "--no-plot", "--realtime"])
    line = demo.wait_err(DEMO_PIDS, 60.0)
    assert line, demo.err_lines[-10:]
    kids = [int(x) for x in re.search(DEMO_PIDS, line).groups()]
    assert all(alive(k) for k in kids)
    os.kill(demo.pid, sig)                         # the parent only, not its group
    demo.p.wait(15.0)
    left = wait_gone(kids, 15.0)
    assert not left, f"children still running after the demo got {sig.name}: {left}"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP, signal.SIGTERM])
def test_procs_helper_stops_children_on_signal(procs, sig):
    code = ("import sys, time\n"
            "from runtime.procs import ChildProcess, install_stop_handlers\n"
            "install_stop_handlers()\n"
            "kids = [ChildProcess([sys.executable, '-c', 'import time; time.sleep(120)']) for _ in range(2)]\n"
            "print('PIDS', *[k.pid for k in kids], flush=True)\n"
            "time.sleep(120)\n")
    parent = procs([PY, "-c", code])
    got = parent.wait_out("PIDS ", 30.0)
    assert got, parent.err_lines[-10:]
    kids = [int(x) for x in got.split()]
    os.kill(parent.pid, sig)
    assert parent.p.wait(15.0) == 128 + sig
    assert not wait_gone(kids, 10.0)
