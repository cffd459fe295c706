"""Emulated serial-line CAN adapter (Lawicel / slcan ASCII protocol) on TCP.

The SITL stands in for a USB-CAN adapter: python-can's ``slcan`` interface
connects to it through pyserial's ``socket://`` URL handler::

    server = SlcanServer(port=0).start()
    bus = can.Bus(interface="slcan", channel=server.url, bitrate=1000000,
                  sleep_after_open=0)

Everything the client transmits comes out of :meth:`SlcanServer.recv` as a
``can.Message``; :meth:`SlcanServer.send` delivers a frame to the client as if
it had been received from the CAN bus (only while the client has the channel
open, as a real adapter would).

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

One client at a time; a later client waits in the listen backlog until the
current one disconnects. Client disconnects (or :meth:`disconnect_client`,
which simulates pulling the adapter) never stop the server.

Only meant for loopback use by the SITL and tests; timestamps of received
messages are ``time.monotonic()``.
"""

from __future__ import annotations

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


def _hex(s: str, n: int) -> int:
    part = s[:n]
    if len(part) != n:
        raise ValueError("short field")
    return int(part, 16)


def parse_frame_line(line: str) -> can.Message:
    """Parse one slcan frame command (without the trailing ``\\r``). Raises ValueError."""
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
        dlc = int(dlc_ch, 16)
        length = CAN_FD_DLC[dlc]
    else:
        if not dlc_ch.isdigit() or int(dlc_ch) > 8:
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
    if len(hexdata) != 2 * length:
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


class SlcanServer:
    """slcan adapter emulation on ``host:port`` (TCP, port 0 = ephemeral)."""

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
    ):
        self.host = host
        self._req_port = int(port)
        if tx_ack not in ("lawicel", "cr", "none"):
            raise ValueError("tx_ack must be 'lawicel', 'cr' or 'none'")
        self.tx_ack = tx_ack
        self.version = version
        self.serial_number = serial_number
        self.poll_s = float(poll_s)
        self.send_timeout_s = float(send_timeout_s)
        self._rxq: "queue.Queue[can.Message]" = queue.Queue(maxsize=rx_queue_max)
        self._lock = threading.Lock()  # guards _client and writes to it
        self._lsock: Optional[socket.socket] = None
        self._client: Optional[socket.socket] = None
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._connected_evt = threading.Event()
        self.port: Optional[int] = None
        # adapter state (reset on each new connection, like a freshly plugged adapter)
        self.is_open = False
        self.listen_only = False
        self.bitrate: Optional[int] = None
        self.timestamps = False
        self._overrun = False
        # counters
        self.connections = 0
        self.disconnects = 0
        self.frames_from_client = 0
        self.frames_to_client = 0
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
        ls.listen(1)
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
    def connected(self) -> bool:
        return self._client is not None

    def wait_connected(self, timeout: float) -> bool:
        return self._connected_evt.wait(timeout)

    def wait_open(self, timeout: float) -> bool:
        """Wait until a client has connected and opened the channel (``O``/``L``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._client is not None and self.is_open:
                return True
            time.sleep(0.005)
        return self._client is not None and self.is_open

    def stop(self) -> None:
        """Close the client and the listening socket; join the thread."""
        self._stop.set()
        self.disconnect_client()
        ls, self._lsock = self._lsock, None
        if ls is not None:
            try:
                ls.close()
            except OSError:
                pass
        th, self._thread = self._thread, None
        if th is not None:
            th.join(timeout=2.0)

    close = stop

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def disconnect_client(self) -> bool:
        """Drop the current client connection (simulated adapter unplug)."""
        with self._lock:
            c = self._client
        if c is None:
            return False
        self._drop(c)
        return True

    # ----------------------------------------------------------- SITL API
    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        """Next frame transmitted by the client, or None after ``timeout`` s (thread-safe)."""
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
        """Deliver ``msg`` to the client as a received bus frame (thread-safe).

        Returns False (and counts ``dropped_to_client``) when no client is
        connected or its channel is closed.
        """
        if self._client is None or not self.is_open:
            self.dropped_to_client += 1
            return False
        ts = int(time.monotonic() * 1000) if self.timestamps else None
        try:
            line = format_frame_line(msg, ts)
        except (ValueError, AttributeError, TypeError):
            self.dropped_to_client += 1
            return False
        if self._write(line):
            self.frames_to_client += 1
            return True
        self.dropped_to_client += 1
        return False

    # ----------------------------------------------------------- internals
    def _write(self, data: bytes, client: Optional[socket.socket] = None) -> bool:
        with self._lock:
            c = self._client if client is None else client
            if c is None or c is not self._client:
                return False
            try:
                c.sendall(data)
                return True
            except OSError:
                pass
        self._drop(c)
        return False

    def _drop(self, c: socket.socket) -> None:
        with self._lock:
            if self._client is not c:
                return
            self._client = None
            self._connected_evt.clear()
            self.is_open = False
            self.disconnects += 1
        try:
            c.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            c.close()
        except OSError:
            pass

    def _run(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            client = self._client
            if client is None:
                ls = self._lsock
                if ls is None:
                    return
                try:
                    r, _, _ = select.select([ls], [], [], self.poll_s)
                    if not r:
                        continue
                    c, _addr = ls.accept()
                except (OSError, ValueError):
                    if self._stop.is_set():
                        return
                    time.sleep(self.poll_s)
                    continue
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                c.settimeout(self.send_timeout_s)
                with self._lock:
                    self.is_open = False
                    self.listen_only = False
                    self.bitrate = None
                    self.timestamps = False
                    self._overrun = False
                    self._client = c
                    self.connections += 1
                    self._connected_evt.set()
                buf.clear()
                continue
            try:
                r, _, _ = select.select([client], [], [], self.poll_s)
                if not r:
                    continue
                data = client.recv(4096)
            except (OSError, ValueError):
                data = b""
            if not data:
                self._drop(client)
                continue
            buf.extend(data)
            while True:
                i = buf.find(b"\r")
                if i < 0:
                    break
                line = bytes(buf[:i]).strip(b"\n")
                del buf[: i + 1]
                reply = self._handle(line)
                if reply and not self._write(reply, client):
                    break
            if len(buf) > _MAX_LINE:
                self.bad_lines += 1
                buf.clear()
                self._write(_BELL, client)

    def _handle(self, raw: bytes) -> bytes:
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
            if not self.is_open or self.listen_only:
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
                self._overrun = True
            if self.tx_ack == "lawicel":
                return b"Z\r" if msg.is_extended_id else b"z\r"
            return _OK if self.tx_ack == "cr" else b""
        if c == "O" and len(line) == 1:
            self.is_open, self.listen_only = True, False
            return _OK
        if c == "L" and len(line) == 1:
            self.is_open, self.listen_only = True, True
            return _OK
        if c == "C" and len(line) == 1:
            self.is_open = False
            return _OK
        if c == "S" and len(line) == 2 and line[1] in _BITRATE_CODES:
            if self.is_open:
                return _BELL
            self.bitrate = _BITRATE_CODES[line[1]]
            return _OK
        if c == "s" and len(line) == 5:
            if self.is_open:
                return _BELL
            try:
                int(line[1:], 16)
            except ValueError:
                return _BELL
            self.bitrate = None
            return _OK
        if c == "Y" and line[1:] in ("2", "5"):
            return _OK
        if c in "Vv" and len(line) == 1:
            return f"{c}{self.version}\r".encode()
        if c == "N" and len(line) == 1:
            return f"N{self.serial_number}\r".encode()
        if c == "F" and len(line) == 1:
            flags = 0x08 if self._overrun else 0x00  # bit 3: data overrun
            self._overrun = False
            return f"F{flags:02X}\r".encode()
        if c == "Z" and line[1:] in ("0", "1"):
            self.timestamps = line[1] == "1"
            return _OK
        if c in "Mm" and len(line) == 9:
            return _OK
        self.bad_lines += 1
        return _BELL
