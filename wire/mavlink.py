"""MAVLink 2 links for the daemon and the SITL: pymavlink URLs in, framed messages out.

Protocol work (framing, CRC with CRC_EXTRA, MAVLink 2 payload truncation, field packing) is pymavlink's
`pymavlink.dialects.v20.common` (a link may load `ardupilotmega` instead: `Link(..., dialect=...)`);
this module only moves bytes and adds what a control loop needs:

* URLs in pymavlink's syntax: ``udpin:HOST:PORT`` (bind; alias ``udp:``), ``udpout:HOST:PORT`` (send to),
  ``tcp:HOST:PORT`` (connect), and a serial device ``/dev/ttyUSB0[,BAUD]``. Port 0 in ``udpin:`` binds a
  free port (see `Link.local_address`).
* UDP is parsed one datagram at a time: a truncated or corrupt frame never poisons the next datagram.
  Every datagram or byte run that does not yield a valid frame is *counted* (`Link.rx_errors`, by reason:
  ``bad_crc``, ``bad_prefix``, ``bad_length``, ``truncated``, ``unknown_msg``, ``bad_other``), never raised.
* ``udpin`` links reply to every peer that has sent at least one *valid* frame in the last
  ``client_timeout_s`` (pymavlink's own ``mavudp`` adds any sender, garbage or not).
* ``udpout`` sockets are connected: the kernel drops datagrams from anyone but the peer.
* Nothing here raises on a dead peer (ECONNREFUSED etc.): errors are counted (`Link.tx_errors`).
* A stream link (``tcp:``, serial) whose peer is gone (EOF, a read error) is closed and marked down
  (`up`, `down_reason`, `link_change()`); `maintain()` reopens it at most every ``reopen_interval_s``
  (TCP: a non-blocking connect, so the caller never waits). A down link is left out of `wait_readable`:
  no busy loop on a dead descriptor.

No imports from `sitl`: this file ships with the daemon.
"""
from __future__ import annotations

import errno
import math
import os
import socket
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from . import mavlink_esc  # noqa: E402

M = mavlink2                      # message classes and enums, e.g. M.MAV_FRAME_LOCAL_NED
mavlink_esc.register(M)           # ESC_INFO / ESC_STATUS: WIP in common.xml, left out of pymavlink's dialect
UDP_MAX = 65535

# identities
MAV_COMP_ID_ONBOARD_COMPUTER = M.MAV_COMP_ID_ONBOARD_COMPUTER          # 191: rtd
MAV_COMP_ID_VIO = M.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY               # 197: rt-sitl's odometry source

NAN21 = [math.nan] + [0.0] * 20   # ODOMETRY covariance "unknown": first element NaN
_ZERO16 = [0.0] * 16


class LinkError(OSError):
    """A link could not be opened (bad URL, port in use, no such device)."""


@dataclass(frozen=True)
class Url:
    kind: str          # "udpin" | "udpout" | "tcp" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 115200


def parse_url(url: str, default_baud: int = 115200) -> Url:
    """Parse a pymavlink-style connection string. Raises ValueError with a readable reason."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError("empty connection string")
    u = url.strip()
    for prefix, kind in (("udpin:", "udpin"), ("udp:", "udpin"), ("udpout:", "udpout"), ("tcp:", "tcp")):
        if u.startswith(prefix):
            rest = u[len(prefix):]
            host, sep, port = rest.rpartition(":")
            if not sep or not host:
                raise ValueError(f"{url!r}: expected {prefix}HOST:PORT")
            try:
                p = int(port)
            except ValueError:
                raise ValueError(f"{url!r}: port {port!r} is not a number") from None
            if not 0 <= p <= 65535 or (p == 0 and kind != "udpin"):
                raise ValueError(f"{url!r}: port out of range")
            return Url(kind, host=host, port=p)
    if u.startswith(("tcpin:", "udpbcast:", "mcast:", "wsserver:", "ws:")):
        raise ValueError(f"{url!r}: scheme not supported by rtd (use udpin:, udpout:, tcp: or a serial device)")
    if ":" in u and not u.startswith("/"):
        raise ValueError(f"{url!r}: unknown scheme (use udpin:, udpout:, tcp: or a serial device)")
    dev, sep, baud = u.partition(",")
    b = default_baud
    if sep:
        try:
            b = int(baud)
        except ValueError:
            raise ValueError(f"{url!r}: baud {baud!r} is not a number") from None
        if b <= 0:
            raise ValueError(f"{url!r}: baud must be > 0")
    return Url("serial", device=dev, baud=b)


DIALECTS = ("common", "ardupilotmega")


def dialect_module(name: str = "common"):
    """pymavlink's module of a dialect: "common" (default) or "ardupilotmega" (ArduPilot's messages, e.g.
    AHRS2, SIMSTATE, EKF_STATUS_REPORT, parsed instead of counted as unknown frames)."""
    if name == "common":
        return mavlink2
    if name == "ardupilotmega":
        from pymavlink.dialects.v20 import ardupilotmega
        return ardupilotmega
    raise ValueError(f"unknown MAVLink dialect {name!r} (known: {', '.join(DIALECTS)})")


def new_mav(source_system: int, source_component: int, dialect: str = "common"):
    mav = dialect_module(dialect).MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    return mav


def _classify(bad) -> str:
    reason = str(getattr(bad, "reason", "")).lower()
    if "crc" in reason:
        return "bad_crc"
    if "prefix" in reason:
        return "bad_prefix"
    if "length" in reason or "unpack" in reason:
        return "bad_length"
    return "bad_other"


class Link:
    """One MAVLink connection. `read()` is non-blocking; use `fileno()` with select to wait."""

    def __init__(self, url: str, name: str = "link", source_system: int = 1,
                 source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER, client_timeout_s: float = 10.0,
                 baud: int = 115200, dialect: str = "common"):
        self.url = url
        self.dialect = dialect
        self.name = name
        self.spec = parse_url(url, baud)
        self.mav = new_mav(source_system, source_component, dialect)
        self.client_timeout_s = float(client_timeout_s)
        self.clients: dict[tuple, float] = {}      # udpin peers -> last valid rx (monotonic)
        self.rx_msgs = 0
        self.rx_datagrams = 0
        self.rx_errors: dict[str, int] = {}
        self.tx_msgs = 0
        self.tx_errors = 0
        self._sock = None
        self._serial = None
        self._stream = False
        self.up = True
        self.down_reason = ""
        self.reopen_interval_s = 1.0
        self.losses = 0                 # stream peer lost (EOF / read error)
        self.reopens = 0                # successful reopens
        self._connecting = False
        self._next_reopen = -math.inf
        self._reported_up = True
        self.tap = None                 # callable(frame bytes): every valid frame received and sent (.tlog)
        self._open()

    # ---- open / close -------------------------------------------------------------------------------
    def _open(self):
        s = self.spec
        try:
            if s.kind in ("udpin", "udpout"):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                except OSError:
                    pass
                if s.kind == "udpin":
                    sock.bind((s.host, s.port))
                else:
                    sock.connect((s.host, s.port))
                sock.setblocking(False)
                self._sock = sock
            elif s.kind == "tcp":
                sock = socket.create_connection((s.host, s.port), timeout=5.0)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.setblocking(False)
                self._sock = sock
                self._stream = True
            else:
                import serial   # pyserial; only needed in the field
                self._serial = serial.Serial(s.device, s.baud, timeout=0, write_timeout=0)
                self._stream = True
        except (OSError, ValueError) as e:
            raise LinkError(f"{self.url}: {getattr(e, 'strerror', None) or e}") from None
        except ImportError as e:
            raise LinkError(f"{self.url}: serial links need pyserial ({e})") from None

    def close(self):
        for h in (self._sock, self._serial):
            if h is not None:
                try:
                    h.close()
                except OSError:
                    pass
        self._sock = self._serial = None

    @property
    def is_open(self) -> bool:
        return self._sock is not None or self._serial is not None

    def fileno(self) -> int:
        if self._sock is not None:
            return self._sock.fileno()
        if self._serial is not None:
            return self._serial.fileno()
        raise ValueError(f"link {self.name} is down")

    # ---- loss and reopen (stream links) ------------------------------------------------------------------
    def _lost(self, reason: str):
        self.close()
        self._connecting = False
        if self.up:
            self.losses += 1
        self.up = False
        self.down_reason = reason
        self._next_reopen = time.monotonic() + self.reopen_interval_s

    def maintain(self, now: float | None = None) -> None:
        """Reopen a lost stream link (at most every reopen_interval_s); finish a pending TCP connect.
        Non-blocking; never raises."""
        if not self._stream or self.up:
            return
        now = time.monotonic() if now is None else now
        if self._connecting:
            import select
            try:
                _, w, _ = select.select([], [self._sock], [], 0)
                if not w:
                    if now >= self._next_reopen + 5.0:        # connect pending too long: start again
                        self._lost("connect timed out")
                    return
                err = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            except (OSError, ValueError) as e:
                err = getattr(e, "errno", None) or errno.EIO
            if err:
                self._lost(f"reconnect failed: {os.strerror(err)}")
                return
            self._connecting = False
            self._up_again()
            return
        if now < self._next_reopen:
            return
        self._next_reopen = now + self.reopen_interval_s
        s = self.spec
        try:
            if s.kind == "tcp":
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.setblocking(False)
                err = sock.connect_ex((s.host, s.port))
                if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
                    sock.close()
                    self.down_reason = f"reconnect failed: {os.strerror(err)}"
                    return
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._sock = sock
                self._connecting = err != 0
                if not self._connecting:
                    self._up_again()
            else:
                self._open()
                self._up_again()
        except (OSError, ValueError, LinkError) as e:
            self.close()
            self.down_reason = f"reopen failed: {getattr(e, 'strerror', None) or e}"

    def _up_again(self):
        self.up = True
        self.down_reason = ""
        self.reopens += 1
        self.mav = new_mav(self.mav.srcSystem, self.mav.srcComponent, self.dialect)   # no half frame from the old peer

    def link_change(self):
        """(up, reason) when the link state changed since the last call, else None."""
        if self.up == self._reported_up:
            return None
        self._reported_up = self.up
        return self.up, self.down_reason

    @property
    def local_address(self) -> str:
        if self._sock is not None:
            h, p = self._sock.getsockname()[:2]
            return f"{h}:{p}"
        return self.spec.device

    # ---- receive ------------------------------------------------------------------------------------
    def _count(self, key: str, n: int = 1):
        self.rx_errors[key] = self.rx_errors.get(key, 0) + n

    @property
    def rx_error_total(self) -> int:
        """Datagrams/bytes that were no valid MAVLink. Frames of messages outside common.xml
        (``unknown_msg``, e.g. ardupilotmega messages from a ground station) are counted apart."""
        return sum(v for k, v in self.rx_errors.items() if k != "unknown_msg")

    def _parse(self, data: bytes, per_datagram: bool) -> list:
        mav = self.mav
        if per_datagram:
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        out = []
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:     # pymavlink should not raise with robust_parsing; never let it reach the loop
            self._count("bad_other")
            msgs = []
        for m in msgs:
            tid = m.get_type()
            if tid == "BAD_DATA":
                self._count(_classify(m))
            elif m.get_msgId() < 0:          # MAVLink_unknown: valid frame, id not in common.xml
                self._count("unknown_msg")
            else:
                out.append(m)
        if per_datagram and mav.buf_len() > 0:
            self._count("truncated")
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self.rx_msgs += len(out)
        if self.tap is not None:
            for m in out:
                self.tap(m.get_msgbuf())
        return out

    def read(self, max_datagrams: int = 4096, budget_s: float = 0.005) -> list:
        """All valid messages pending now: the socket is drained (non-blocking), bounded by
        `max_datagrams` reads and `budget_s` of time; what is left waits for the next call."""
        out: list = []
        t_end = time.perf_counter() + budget_s
        if self._stream:
            if not self.up or self._connecting or not self.is_open:
                return out
            for i in range(max_datagrams):
                if i & 15 == 15 and time.perf_counter() > t_end:
                    break
                try:
                    data = self._sock.recv(4096) if self._sock is not None else self._serial.read(4096)
                except BlockingIOError:
                    break
                except (OSError, ValueError) as e:     # serial: SerialException (an OSError) when unplugged
                    self._count("socket_error")
                    self._lost(f"read error: {getattr(e, 'strerror', None) or e}")
                    break
                if not data:
                    if self._sock is not None:         # TCP: EOF, the peer closed
                        self._lost("peer closed the connection")
                    break                              # serial (timeout=0): no data now
                out.extend(self._parse(data, per_datagram=False))
            return out
        sock = self._sock
        server = self.spec.kind == "udpin"
        for i in range(max_datagrams):
            if i & 15 == 15 and time.perf_counter() > t_end:
                break
            try:
                data, addr = sock.recvfrom(UDP_MAX)
            except BlockingIOError:
                break
            except OSError as e:   # ECONNREFUSED from a dead udpout peer, etc.
                if e.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.EWOULDBLOCK):
                    self._count("socket_error")
                continue
            self.rx_datagrams += 1
            msgs = self._parse(data, per_datagram=True)
            if msgs and server:
                self.clients[addr] = time.monotonic()
            out.extend(msgs)
        return out

    # ---- send ---------------------------------------------------------------------------------------
    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, msg) -> bool:
        return self.write(self.pack(msg))

    def write(self, buf: bytes) -> bool:
        ok = True
        if not self.is_open or self._connecting:
            self.tx_errors += 1
            return False
        if self.tap is not None and self.has_peer:
            self.tap(buf)
        try:
            if self._serial is not None:
                self._serial.write(buf)
            elif self.spec.kind == "udpin":
                if not self.clients:
                    return True          # nobody to serve yet: not an error
                now = time.monotonic()
                stale = []
                for addr, seen in self.clients.items():
                    if self.client_timeout_s > 0 and now - seen > self.client_timeout_s:
                        stale.append(addr)
                        continue
                    try:
                        self._sock.sendto(buf, addr)
                    except OSError:
                        self.tx_errors += 1
                        ok = False
                for addr in stale:
                    del self.clients[addr]
            else:
                self._sock.send(buf)
        except (OSError, ValueError):
            self.tx_errors += 1
            return False
        self.tx_msgs += 1
        return ok

    @property
    def has_peer(self) -> bool:
        return self.spec.kind != "udpin" or bool(self.clients)


# ---- message builders (shared by rtd, rt-sitl and the tests) --------------------------------------------

def heartbeat(mav_type: int, autopilot: int, base_mode: int, custom_mode: int, system_status: int):
    return M.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode, system_status, 3)


def statustexts(severity: int, text: str, chunk_id: int = 0) -> list:
    """STATUSTEXT(s) for `text`; longer than 50 characters is split into chunks (MAVLink 2 id/chunk_seq)."""
    raw = text.encode("ascii", "replace")
    if len(raw) <= 50:
        return [M.MAVLink_statustext_message(severity, raw, 0, 0)]
    parts = [raw[i:i + 50] for i in range(0, len(raw), 50)]
    cid = chunk_id or 1
    return [M.MAVLink_statustext_message(severity, p, cid, k) for k, p in enumerate(parts)]


def odometry(time_usec: int, eta, nu, frame_id: int = M.MAV_FRAME_LOCAL_NED,
             child_frame_id: int = M.MAV_FRAME_BODY_FRD, quat=None, reset_counter: int = 0,
             quality: int = 0, estimator_type: int = M.MAV_ESTIMATOR_TYPE_NAIVE):
    """ODOMETRY (#331) from NED position + ZYX Euler angles (eta) and body velocities/rates (nu).
    Covariances are "unknown" (first element NaN)."""
    if quat is None:
        from vehicle.kinematics import euler_to_quaternion
        quat = euler_to_quaternion(float(eta[3]), float(eta[4]), float(eta[5]))
    return M.MAVLink_odometry_message(
        int(time_usec), frame_id, child_frame_id, float(eta[0]), float(eta[1]), float(eta[2]),
        [float(q) for q in quat], float(nu[0]), float(nu[1]), float(nu[2]),
        float(nu[3]), float(nu[4]), float(nu[5]), NAN21, NAN21, reset_counter, estimator_type, quality)


def actuator_controls(time_usec: int, commands, armed: bool, lockstep: bool):
    """HIL_ACTUATOR_CONTROLS (#93): all thruster commands of one tick in one frame.

    time_usec echoes the ODOMETRY time_usec the commands answer (the SITL matches them in lockstep);
    mode carries MAV_MODE_FLAG_SAFETY_ARMED when the output is live; flags bit 0 = lockstep (as PX4)."""
    c = commands.tolist() if hasattr(commands, "tolist") else [float(v) for v in commands]
    c = (c + _ZERO16)[:16]
    mode = M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    return M.MAVLink_hil_actuator_controls_message(int(time_usec), c, mode, 1 if lockstep else 0)


def command_long_arm(arm: bool, target_system: int = 1, target_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                     force: bool = False):
    return M.MAVLink_command_long_message(target_system, target_component,
                                          M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                          1.0 if arm else 0.0, 21196.0 if force else 0.0, 0, 0, 0, 0, 0)


def wait_readable(links, timeout: float) -> bool:
    """select() on the links' descriptors; True if one is readable."""
    import select
    if timeout < 0:
        timeout = 0.0
    links = [lk for lk in links if getattr(lk, "is_open", True)]
    if not links:                    # every link down: wait out the timeout, never spin
        time.sleep(timeout)
        return False
    try:
        r, _, _ = select.select(links, [], [], timeout)
    except InterruptedError:
        return False
    except (OSError, ValueError):
        return False
    return bool(r)
