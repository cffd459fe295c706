"""Emulated serial-line CAN adapter (Lawicel / slcan ASCII protocol) on TCP.

The SITL stands in for a USB-CAN adapter: python-can's ``slcan`` interface
connects to it through pyserial's ``socket://`` URL handler::

    server = SlcanServer(port=0).start()
    bus = can.Bus(interface="slcan", channel=server.url, bitrate=1000000,
                  sleep_after_open=0)

It is a CAN bus with up to ``max_clients`` hosts on it, each through its own
emulated adapter (one TCP connection each, with its own channel state), plus
the SITL's own node (the ESC emulation): a frame one host transmits is
received by every other host whose channel is open (not echoed to the sender,
as a real adapter with loopback off) and comes out of :meth:`SlcanServer.recv`
as a ``can.Message``; :meth:`SlcanServer.send` puts a frame of the SITL's node
on the bus, received by every host with an open channel. So python-can's
``can.logger`` / ``can.viewer`` on the same URL see rtd's frames and the ESCs'.

Protocol as spoken by python-can 4.x (``can/interfaces/slcan.py``): the
client writes ``C``, ``S<n>`` (or ``s<btr>``), an empty command (its "no data
bitrate" code), ``O`` twice, then frames ``tiiildd..`` / ``Tiiiiiiiildd..`` /
``riiil`` / ``Riiiiiiiil`` (and CAN FD ``d``/``D``/``b``/``B`` with a hex
DLC), each line ended by ``\\r``; ``V`` and ``N`` for version / serial number.
It splits our output on ``\\r`` (OK) and ``\\a`` (BELL, error) and parses
lines starting with a frame letter; everything else it ignores. We answer
like a Lawicel CAN232: ``\\r`` for OK, ``\\a`` for error, ``z\\r`` / ``Z\\r``
after a standard / extended frame was transmitted, ``Vhhss\\r``,
``Nxxxx\\r``, ``Fxx\\r``. ``tx_ack="cr"`` acknowledges transmitted frames
with a plain ``\\r``, ``tx_ack="none"`` not at all (adapter firmwares differ here); python-can
ignores these acks either way.

A host beyond ``max_clients`` is refused (connection closed, counted). Hosts'
sockets are non-blocking: what a slow host does not read is kept for it (up to
``client_buffer_max`` bytes, then its frames are dropped and counted, as an
adapter whose USB host stopped reading), so one stalled host never delays the
others. Client disconnects (or :meth:`disconnect_client`, which simulates
pulling the adapters) never stop the server.

Only meant for loopback use by the SITL and tests; timestamps of received
messages are ``time.monotonic()``.
"""

from __future__ import annotations

import errno
import queue
import select
import socket
import threading
import time
from typing import Optional

import can
from can.util import CAN_FD_DLC, len2dlc

_BITRATE_CODES = {
    "0": 10000,
    "1": 20000,
    "2": 50000,
    "3": 100000,
    "4": 125000,
    "5": 250000,
    "6": 500000,
    "7": 750000,
    "8": 1000000,
    "9": 83300,
}

_OK = b"\r"
_BELL = b"\a"
_MAX_LINE = 256


_HEX = frozenset("0123456789abcdefABCDEF")


def _is_hex(s: str) -> bool:
    return all(ch in _HEX for ch in s)


def _hex(s: str, n: int) -> int:
    part = s[:n]
    if len(part) != n or not _is_hex(part):   # int(.., 16) alone takes a sign, blanks and underscores
        raise ValueError("short or non-hex field")
    return int(part, 16)


def parse_frame_line(line: str) -> can.Message:
    """Parse one slcan frame command (without the trailing ``\\r``). Raises ValueError for anything that is not
    exactly a frame line: id and data in hex digits only, the dlc a digit (classic) or a hex digit (FD), the data
    as long as the dlc says."""
    if not line or line[0] not in "tTrRdDbB":
        raise ValueError("not a frame line")
    kind = line[0]
    extended = kind in "TRDB"
    id_len = 8 if extended else 3
    can_id = _hex(line[1:], id_len)
    if extended and can_id >= (1 << 29):
        raise ValueError("extended id out of range")
    if not extended and can_id >= (1 << 11):
        raise ValueError("standard id out of range")
    pos = 1 + id_len
    dlc_ch = line[pos : pos + 1]
    if not dlc_ch:
        raise ValueError("missing dlc")
    pos += 1
    is_fd = kind in "dDbB"
    if is_fd:
        if not _is_hex(dlc_ch):
            raise ValueError("bad dlc")
        length = CAN_FD_DLC[int(dlc_ch, 16)]
    else:
        if dlc_ch not in "012345678":
            raise ValueError("bad dlc")
        length = int(dlc_ch)
    if kind in "rR":
        if len(line) != pos:
            raise ValueError("trailing characters")
        return can.Message(
            arbitration_id=can_id,
            is_extended_id=extended,
            is_remote_frame=True,
            dlc=length,
            timestamp=time.monotonic(),
        )
    hexdata = line[pos:]
    if len(hexdata) != 2 * length or not _is_hex(hexdata):
        raise ValueError("data length does not match dlc")
    data = bytes.fromhex(hexdata)
    return can.Message(
        arbitration_id=can_id,
        is_extended_id=extended,
        is_fd=is_fd,
        bitrate_switch=kind in "bB",
        dlc=length,
        data=data,
        timestamp=time.monotonic(),
    )


def format_frame_line(msg, timestamp_ms: Optional[int] = None) -> bytes:
    """slcan text (with ``\\r``) for a frame travelling adapter -> host."""
    if msg.is_remote_frame:
        s = f"R{msg.arbitration_id:08X}{msg.dlc:d}" if msg.is_extended_id else f"r{msg.arbitration_id:03X}{msg.dlc:d}"
    elif msg.is_fd:
        letter = ("B" if msg.is_extended_id else "b") if msg.bitrate_switch else ("D" if msg.is_extended_id else "d")
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        s = f"{letter}{ident}{len2dlc(len(msg.data)):X}" + bytes(msg.data).hex().upper()
    else:
        data = bytes(msg.data)
        if len(data) > 8:
            raise ValueError("classic CAN frame with more than 8 bytes")
        s = (f"T{msg.arbitration_id:08X}" if msg.is_extended_id else f"t{msg.arbitration_id:03X}") + f"{len(data):d}"
        s += data.hex().upper()
    if timestamp_ms is not None:
        s += f"{timestamp_ms % 60000:04X}"
    return s.encode("ascii") + b"\r"


class _Client:
    """One host on the emulated bus: its connection and its adapter's state (reset on each connection, like a
    freshly plugged adapter)."""

    __slots__ = ("sock", "rx", "out", "is_open", "listen_only", "bitrate", "timestamps", "overrun", "addr")

    def __init__(self, sock: socket.socket, addr):
        self.sock = sock
        self.addr = addr
        self.rx = bytearray()
        self.out = bytearray()
        self.is_open = False
        self.listen_only = False
        self.bitrate: Optional[int] = None
        self.timestamps = False
        self.overrun = False


class SlcanServer:
    """slcan adapter emulation on ``host:port`` (TCP, port 0 = ephemeral): a bus shared by up to ``max_clients``
    hosts and the SITL's node (see the module doc)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        tx_ack: str = "lawicel",
        version: str = "1013",
        serial_number: str = "SITL",
        rx_queue_max: int = 10000,
        poll_s: float = 0.02,
        send_timeout_s: float = 1.0,
        max_clients: int = 8,
        client_buffer_max: int = 1 << 20,
        sndbuf: Optional[int] = None,
    ):
        self.host = host
        self._req_port = int(port)
        if tx_ack not in ("lawicel", "cr", "none"):
            raise ValueError("tx_ack must be 'lawicel', 'cr' or 'none'")
        self.tx_ack = tx_ack
        self.version = version
        self.serial_number = serial_number
        self.poll_s = float(poll_s)
        self.send_timeout_s = float(send_timeout_s)   # kept for callers; hosts' sockets are non-blocking
        self.max_clients = int(max_clients)
        self.client_buffer_max = int(client_buffer_max)
        self.sndbuf = sndbuf            # SO_SNDBUF of each host's socket (None: the system's, autotuned)
        self._rxq: "queue.Queue[can.Message]" = queue.Queue(maxsize=rx_queue_max)
        self._lock = threading.RLock()  # guards _clients and writes to them
        self._lsock: Optional[socket.socket] = None
        self._clients: list[_Client] = []
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._connected_evt = threading.Event()
        self.port: Optional[int] = None
        # counters
        self.connections = 0
        self.disconnects = 0
        self.refused = 0
        self.frames_from_client = 0
        self.frames_to_client = 0       # frames of the SITL's node received by at least one host
        self.frames_between_clients = 0  # deliveries of one host's frame to another host
        self.dropped_to_client = 0
        self.rx_overflow = 0
        self.bad_lines = 0
        self.commands = 0

    # ----------------------------------------------------------- lifecycle
    def start(self) -> "SlcanServer":
        if self._thread is not None:
            return self
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind((self.host, self._req_port))
        ls.listen(self.max_clients)
        self._lsock = ls
        self.port = ls.getsockname()[1]
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"slcan-server:{self.port}", daemon=True)
        self._thread.start()
        return self

    @property
    def url(self) -> str:
        """pyserial URL for python-can's ``channel`` argument."""
        return f"socket://{self.host}:{self.port}"

    @property
    def clients(self) -> int:
        """Hosts connected now."""
        return len(self._clients)

    @property
    def connected(self) -> bool:
        return bool(self._clients)

    def _first(self) -> Optional[_Client]:
        cl = self._clients
        return cl[0] if cl else None

    # the adapter state of the first host connected (the daemon's, in the SITL)
    @property
    def is_open(self) -> bool:
        c = self._first()
        return c is not None and c.is_open

    @property
    def listen_only(self) -> bool:
        c = self._first()
        return c is not None and c.listen_only

    @property
    def bitrate(self) -> Optional[int]:
        c = self._first()
        return None if c is None else c.bitrate

    @property
    def timestamps(self) -> bool:
        c = self._first()
        return c is not None and c.timestamps

    def open_clients(self) -> int:
        """Hosts whose channel is open (they receive the bus's frames)."""
        return sum(1 for c in list(self._clients) if c.is_open)

    def wait_connected(self, timeout: float) -> bool:
        return self._connected_evt.wait(timeout)

    def wait_open(self, timeout: float, clients: int = 1) -> bool:
        """Wait until ``clients`` hosts have connected and opened their channel (``O``/``L``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.open_clients() >= clients:
                return True
            time.sleep(0.005)
        return self.open_clients() >= clients

    def stop(self) -> None:
        """Close the listening socket, then the clients; join the thread. The listener first: a host that
        reconnects at once (rtd's reopen) is refused, not taken into the backlog between the two closes (a
        brief false "restored" of the unplugged adapter)."""
        self._stop.set()
        ls, self._lsock = self._lsock, None
        if ls is not None:
            try:
                ls.close()
            except OSError:
                pass
        self.disconnect_client()
        th, self._thread = self._thread, None
        if th is not None:
            th.join(timeout=2.0)

    close = stop

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def disconnect_client(self) -> bool:
        """Drop every host connection (simulated adapter unplug). False if none was connected."""
        with self._lock:
            cl = list(self._clients)
        for c in cl:
            self._drop(c)
        return bool(cl)

    # ----------------------------------------------------------- SITL API
    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        """Next frame transmitted by a host, or None after ``timeout`` s (thread-safe)."""
        try:
            if timeout is not None and timeout <= 0:
                return self._rxq.get_nowait()
            return self._rxq.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, max_frames: int = 10000) -> list:
        """All frames already received (at most ``max_frames``), without waiting."""
        out = []
        for _ in range(max_frames):
            try:
                out.append(self._rxq.get_nowait())
            except queue.Empty:
                break
        return out

    def send(self, msg) -> bool:
        """Put ``msg`` on the bus from the SITL's node: received by every host with an open channel
        (thread-safe). Returns False (and counts ``dropped_to_client``) when no host received it."""
        n = self._broadcast(msg, None)
        if n:
            self.frames_to_client += 1
            return True
        self.dropped_to_client += 1
        return False

    def send_raw(self, data: bytes) -> int:
        """Write ``data`` as it is to every connected host, as a faulty adapter would (tests of the hosts'
        parsers: malformed lines, non-ASCII bytes). Returns the number of hosts written to."""
        with self._lock:
            cl = list(self._clients)
        return sum(1 for c in cl if self._write(c, bytes(data)))

    # ----------------------------------------------------------- internals
    def _broadcast(self, msg, sender: Optional[_Client]) -> int:
        """Deliver ``msg`` to every open host but ``sender``; the number of hosts it reached."""
        n = 0
        lines: dict = {}
        with self._lock:
            cl = [c for c in self._clients if c is not sender and c.is_open]
        for c in cl:
            key = c.timestamps
            if key not in lines:
                try:
                    lines[key] = format_frame_line(msg, int(time.monotonic() * 1000) if key else None)
                except (ValueError, AttributeError, TypeError):
                    return 0
            if self._write(c, lines[key]):
                n += 1
        return n

    def _write(self, c: _Client, data: bytes) -> bool:
        """Queue ``data`` for host ``c`` and write what its socket takes now; False if it was dropped."""
        with self._lock:
            if c not in self._clients:
                return False
            if len(c.out) + len(data) > self.client_buffer_max:
                self.dropped_to_client += 1
                return False
            c.out.extend(data)
            ok = self._flush(c)
        if not ok:
            self._drop(c)
        return ok

    def _flush(self, c: _Client) -> bool:
        """Write what host ``c``'s socket takes now (under the lock); False on a dead connection."""
        while c.out:
            try:
                n = c.sock.send(c.out)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    return True
                return False
            if n <= 0:
                return True
            del c.out[:n]
        return True

    def _drop(self, c: _Client) -> None:
        with self._lock:
            if c not in self._clients:
                return
            self._clients.remove(c)
            if not self._clients:
                self._connected_evt.clear()
            self.disconnects += 1
        try:
            c.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            c.sock.close()
        except OSError:
            pass

    def _accept(self, ls: socket.socket) -> None:
        try:
            sock, addr = ls.accept()
        except (OSError, ValueError):
            return
        with self._lock:
            if len(self._clients) >= self.max_clients:
                self.refused += 1
                sock.close()
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self.sndbuf:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(self.sndbuf))
            sock.setblocking(False)
            self._clients.append(_Client(sock, addr))
            self.connections += 1
            self._connected_evt.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            ls = self._lsock
            if ls is None:
                return
            with self._lock:
                cl = list(self._clients)
                wr = [c.sock for c in cl if c.out]
            by_sock = {c.sock: c for c in cl}
            try:
                r, w, _ = select.select([ls] + list(by_sock), wr, [], self.poll_s)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(self.poll_s)          # a socket closed under us: next round has the new set
                continue
            for sock in w:
                c = by_sock.get(sock)
                if c is not None:
                    with self._lock:
                        ok = self._flush(c)
                    if not ok:
                        self._drop(c)
            for sock in r:
                if sock is ls:
                    self._accept(ls)
                    continue
                c = by_sock.get(sock)
                if c is not None:
                    self._read(c)

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except (OSError, ValueError):
            data = b""
        if not data:
            self._drop(c)
            return
        buf = c.rx
        buf.extend(data)
        while True:
            i = buf.find(b"\r")
            if i < 0:
                break
            line = bytes(buf[:i]).strip(b"\n")
            del buf[: i + 1]
            reply = self._handle(c, line)
            if reply and not self._write(c, reply):
                return
        if len(buf) > _MAX_LINE:
            self.bad_lines += 1
            buf.clear()
            self._write(c, _BELL)

    def _handle(self, cl: _Client, raw: bytes) -> bytes:
        self.commands += 1
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            self.bad_lines += 1
            return _BELL
        if not line:
            return _OK  # python-can sends an empty command as "no data bitrate"
        c = line[0]
        if c in "tTrRdDbB":
            if not cl.is_open or cl.listen_only:
                return _BELL
            try:
                msg = parse_frame_line(line)
            except (ValueError, IndexError, KeyError):
                self.bad_lines += 1
                return _BELL
            self.frames_from_client += 1
            try:
                self._rxq.put_nowait(msg)
            except queue.Full:
                self.rx_overflow += 1
                cl.overrun = True
            self.frames_between_clients += self._broadcast(msg, cl)
            if self.tx_ack == "lawicel":
                return b"Z\r" if msg.is_extended_id else b"z\r"
            return _OK if self.tx_ack == "cr" else b""
        if c == "O" and len(line) == 1:
            cl.is_open, cl.listen_only = True, False
            return _OK
        if c == "L" and len(line) == 1:
            cl.is_open, cl.listen_only = True, True
            return _OK
        if c == "C" and len(line) == 1:
            cl.is_open = False
            return _OK
        if c == "S" and len(line) == 2 and line[1] in _BITRATE_CODES:
            if cl.is_open:
                return _BELL
            cl.bitrate = _BITRATE_CODES[line[1]]
            return _OK
        if c == "s" and len(line) == 5:
            if cl.is_open:
                return _BELL
            try:
                int(line[1:], 16)
            except ValueError:
                return _BELL
            cl.bitrate = None
            return _OK
        if c == "Y" and line[1:] in ("2", "5"):
            return _OK
        if c in "Vv" and len(line) == 1:
            return f"{c}{self.version}\r".encode()
        if c == "N" and len(line) == 1:
            return f"N{self.serial_number}\r".encode()
        if c == "F" and len(line) == 1:
            flags = 0x08 if cl.overrun else 0x00  # bit 3: data overrun
            cl.overrun = False
            return f"F{flags:02X}\r".encode()
        if c == "Z" and line[1:] in ("0", "1"):
            cl.timestamps = line[1] == "1"
            return _OK
        if c in "Mm" and len(line) == 9:
            return _OK
        self.bad_lines += 1
        return _BELL
