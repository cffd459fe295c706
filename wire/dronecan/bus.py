"""Bus access: a python-can bus opened from ``[can]`` settings, kept open, and every backend quirk.

`CanBus` is what the ESC device (`wire.dronecan.esc`) talks to: ``send(frames)`` (one transfer), ``received(max_frames,
max_s)`` (the pending frames, within a budget), ``close()``; ``link_ok`` / ``link_reason`` follow what the bus says.
The link goes down on what shows the bus or the port is gone: an I/O error from python-can or pyserial (closed
port, EOF, reset connection), a serial line that accepted no byte for ``write_stall_s`` while data were waiting. It
does *not* go down on what only shows a busy computer or a noisy line (docs/can.md, "Link loss"):

* a malformed adapter line (python-can raises ``ValueError`` / ``IndexError`` while parsing it, or fails to decode
  it as text) is a parse error: counted in ``parse_errors``, skipped, the link kept (`is_parse_error`);
* a write is never judged by a deadline: on a serial line (slcan) the bytes go to the port without blocking
  (`write_some`), what the port does not take now is kept and written first on the next call (``tx_backlog``), and
  a transfer that finds the previous one still not written is dropped (counted in ``tx_dropped``; commands are
  sent every tick, a late one is worth nothing). pyserial 3.5 raises ``SerialTimeoutException`` when the writing
  thread was delayed past the write timeout although every byte went out; such a timeout (from a port without a
  socket or file descriptor, written through pyserial) is counted in ``write_timeouts``, not taken as link loss.

A bus it opened itself is reopened after a failure, at most every ``reopen_interval_s``, in a helper thread so that a
slow open never stalls the control loop. It never raises on bus trouble.

Written against python-can 4.6.1 and pyserial 3.5, the versions installed in the venv (pyproject.toml asks for
python-can >= 4.3, pyserial >= 3.5; tests/unit/test_dronecan_bus.py runs each workaround against the installed
python-can, so an upgrade that changes what it works around shows there). The slcan backend
(``can.interfaces.slcan.slcanBus``) needs these workarounds (`ReadAheadPort`, `slcan_write` / `write_some`,
`rx_pending`, `shutdown_bus`, `discard_bad_line`); each says what in those versions it works around. They only apply
to serial-line buses (the ones with a ``serialPortOrig`` attribute); socketcan, virtual and every other backend go
through plain ``bus.send`` / ``bus.recv``.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import socket
import threading
import time
from typing import Any, Callable, Iterator, Optional

from .codec import can_module

log = logging.getLogger(__name__)


class ReadAheadPort:
    """Wraps the pyserial port of a python-can ``slcan`` bus so that its byte-by-byte reads come from memory.

    python-can 4.6.1 ``slcanBus._read`` reads ``serialPortOrig.in_waiting`` once and then calls
    ``serialPortOrig.read(1)`` that many times (at least once) per loop; through pyserial 3.5 each ``read(1)`` is a
    ``select`` plus a ``recv`` (``socket://``) or a ``read`` (a tty), and the ``socket://`` handler's
    ``in_waiting`` is only 0 or 1 (``select`` readiness, not a byte count): a 27-byte frame line costs ~50 system
    calls, and even the adapter's 2-byte transmit acks (``Z\\r``, three per 8-thruster RawCommand) cost ~0.1 ms per
    tick. This wrapper fetches everything pending in one call (``recv`` with MSG_DONTWAIT on the socket,
    ``read(in_waiting)`` on a tty) and serves ``read``/``in_waiting`` from that buffer, so ``in_waiting`` is a real
    byte count; when the buffer is empty, ``read`` falls through to the port with its own timeout, so python-can's
    blocking semantics are unchanged. Everything else (write, flush, timeouts, close) passes through to the port.
    """

    __slots__ = ("_port", "_buf")

    def __init__(self, port):
        object.__setattr__(self, "_port", port)
        object.__setattr__(self, "_buf", bytearray())

    def __getattr__(self, name):
        return getattr(self._port, name)

    def __setattr__(self, name, value):
        setattr(self._port, name, value)

    @property
    def port(self):
        """The wrapped pyserial port."""
        return self._port

    def _fill(self) -> None:
        port = self._port
        sock = getattr(port, "_socket", None)      # pyserial 3.5 socket:// keeps its socket as ``_socket``
        if sock is not None:                       # socket:// (the SITL's adapter emulation, ser2net)
            try:
                data = sock.recv(65536, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                import serial  # noqa: PLC0415

                raise serial.SerialException(f"read failed: {exc}") from None
            if not data:
                import serial  # noqa: PLC0415

                raise serial.SerialException("socket disconnected")
        else:
            n = port.in_waiting
            if not n:
                return
            data = port.read(n)
        self._buf.extend(data)

    @property
    def in_waiting(self) -> int:
        if not self._buf:
            self._fill()
        return len(self._buf)

    def read(self, size: int = 1) -> bytes:
        buf = self._buf
        if not buf:
            self._fill()
            if not buf:
                return self._port.read(size)
        out = bytes(buf[:size])
        del buf[:size]
        return out

    def reset_input_buffer(self) -> None:
        self._buf.clear()
        self._port.reset_input_buffer()


def serial_port(bus) -> Any:
    """The pyserial port of a python-can serial-line bus (slcan: ``serialPortOrig``), else None."""
    return getattr(bus, "serialPortOrig", None)


def install_read_ahead(bus):
    """Install `ReadAheadPort` on a python-can serial-line (slcan) bus; other buses are returned as they are."""
    port = serial_port(bus)
    if port is not None and not isinstance(port, ReadAheadPort):
        try:
            bus.serialPortOrig = ReadAheadPort(port)
        except Exception:  # an unexpected bus class: keep python-can's own reader
            pass
    return bus


def slcan_lines(frames: list) -> bytes:
    """The ASCII lines python-can 4.6.1 ``slcanBus.send`` writes for classic data frames, joined.

    ``T<8 hex id><dlc><hex data>\\r`` for a 29-bit id, ``t<3 hex id><dlc><hex data>\\r`` for an 11-bit one;
    remote and FD frames are refused (python-can has its own letters for those; DroneCAN uses neither)."""
    parts = []
    for m in frames:
        if m.is_remote_frame or m.is_fd:
            raise ValueError("slcan_write: classic data frames only")
        data = bytes(m.data)
        if m.is_extended_id:
            parts.append(b"T%08X%d%s\r" % (m.arbitration_id, len(data), data.hex().upper().encode()))
        else:
            parts.append(b"t%03X%d%s\r" % (m.arbitration_id, len(data), data.hex().upper().encode()))
    return b"".join(parts)


def slcan_write(port, frames: list, timeout: Optional[float]) -> int:
    """All frames of one transfer to a python-can slcan bus's port in one write; the number of bytes taken.

    python-can 4.6.1 ``slcanBus.send`` formats one frame and ``_write`` does ``write`` + ``flush`` per frame: an
    8-thruster RawCommand (3 frames) is three system calls and the frames may reach the adapter in separate
    segments, each write judged by a deadline. This writes the same lines (`slcan_lines`) with one `write_some`.
    """
    return write_some(port, slcan_lines(frames), timeout)


def _nonblocking_fd(port) -> Optional[int]:
    fd = getattr(port, "fd", None)
    if not isinstance(fd, int) or fd < 0:
        return None
    try:
        import fcntl  # noqa: PLC0415  (POSIX only)

        return fd if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_NONBLOCK else None
    except (ImportError, OSError):
        return None


def write_some(port, data: bytes, timeout: Optional[float]) -> int:
    """Write ``data`` to a serial-line bus's port without waiting; the number of bytes the port took.

    pyserial 3.5's ``write`` with a write timeout raises ``SerialTimeoutException`` whenever the timeout has
    expired after its ``send`` / ``os.write`` returned, i.e. when the writing thread was descheduled for longer
    than the timeout, even though every byte went out (under CPU load that is the normal case); with
    ``write_timeout = 0`` it spins on a full buffer. So this writes to the socket (``socket://``: pyserial keeps it
    non-blocking as ``_socket``) or to the file descriptor (a tty: pyserial opens it ``O_NONBLOCK``) itself: a full
    buffer takes 0 bytes, an I/O error raises ``serial.SerialException``. A port with neither (pyserial's
    ``loop://``, another platform, a test double) is written with `slcan_write`'s ``write`` + ``flush`` and the
    given timeout, and its ``SerialTimeoutException`` propagates for the caller to count."""
    p = port.port if isinstance(port, ReadAheadPort) else port
    sock = getattr(p, "_socket", None)
    fd = None if sock is not None else _nonblocking_fd(p)
    if sock is None and fd is None:
        if timeout != port.write_timeout:
            port.write_timeout = timeout
        port.write(data)
        port.flush()
        return len(data)
    try:
        return sock.send(data) if sock is not None else os.write(fd, data)
    except (BlockingIOError, InterruptedError):
        return 0
    except OSError as exc:
        import serial  # noqa: PLC0415

        if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
            return 0
        raise serial.SerialException(f"write failed: {exc}") from None


def is_parse_error(exc: BaseException) -> bool:
    """True if python-can raised ``exc`` for one malformed input line rather than for a failing port.

    python-can 4.6.1 ``slcanBus._recv_internal`` parses a frame line with ``int(.., 16)``, indexing and
    ``bytearray.fromhex`` outside any error handling (``ValueError`` / ``IndexError``; ``KeyError`` and
    ``TypeError`` are kept for other drivers' parsers), and ``_read`` decodes the line inside ``error_check``, so a
    non-ASCII line comes as ``CanOperationError`` caused by ``UnicodeDecodeError``. pyserial's errors
    (``SerialException`` is an ``OSError``) and python-can's own I/O errors are not parse errors."""
    if isinstance(exc, OSError):
        return False
    if isinstance(exc, (ValueError, IndexError, KeyError, TypeError)):
        return True
    return isinstance(exc.__cause__, UnicodeDecodeError)


def discard_bad_line(bus) -> None:
    """Drop what python-can buffered of a line it could not decode.

    python-can 4.6.1 ``slcanBus._read`` decodes ``_buffer`` before clearing it: a line that is not ASCII raises
    and stays in the buffer, and every later line is appended to it and fails the same way. Clearing the buffer
    after such an error loses that one line only."""
    buf = getattr(bus, "_buffer", None)
    if isinstance(buf, bytearray):
        buf.clear()


def rx_pending(bus) -> bool:
    """True if a serial-line bus (python-can slcan) has unread input.

    python-can 4.6.1 ``slcanBus.recv(timeout=0)`` still blocks for the port's read timeout (1 ms by default) when
    nothing is there (``_read`` always calls ``read(1)`` once), and returns None for a partial line or a non-frame
    line such as a transmit ack. So a poll asks this first: bytes waiting on the port, or lines python-can queued
    in ``slcanBus._queue`` (``get_version``/``get_serial_number`` put unrelated lines there)."""
    port = serial_port(bus)
    if port is None:
        return False
    try:
        q = getattr(bus, "_queue", None)
        return bool(port.in_waiting) or bool(q is not None and q.qsize())
    except Exception:
        return True  # let recv() raise and report the real error


def shutdown_bus(bus) -> None:
    """Shut a bus down, ignoring errors, leaking no file descriptor.

    python-can 4.6.1 ``slcanBus.shutdown()`` writes ``C`` (close channel) before closing the port, and inside
    ``error_check`` a failing write (peer gone) raises before ``serialPortOrig.close()`` runs; and pyserial 3.5's
    ``socket://`` ``close()`` calls ``socket.shutdown`` and ``socket.close`` in one ``try``, so when shutdown of a
    dead connection raises the socket stays open. Close both ourselves."""
    port = serial_port(bus)
    try:
        bus.shutdown()
    except Exception:
        pass
    if port is None:
        return
    if isinstance(port, ReadAheadPort):
        port = port.port
    sock = getattr(port, "_socket", None)
    if sock is not None:
        try:
            sock.close()
        except Exception:
            pass
    try:
        port.close()
    except Exception:
        pass


def open_bus(bus_kwargs: dict):
    """``can.Bus(**bus_kwargs)`` with the serial-line read-ahead installed; raises what python-can raises."""
    return install_read_ahead(can_module().Bus(**bus_kwargs))


class CanBus:
    """One CAN bus for a device: opened from ``bus_kwargs`` (and reopened after failures) or handed in open.

    Parameters
    ----------
    bus_kwargs:
        ``can.Bus(**bus_kwargs)`` arguments; required unless ``bus`` is given.
    bus:
        An already-open python-can bus (tests). It is never reopened nor shut down; the link comes back to
        ``link_ok`` on the next successful operation.
    reopen_interval_s:
        Minimum time between two open attempts after a failure.
    background_reopen:
        Reopen attempts run in a helper thread (a USB adapter or ``sleep_after_open`` can take a while).
    send_timeout_s:
        Timeout handed to ``bus.send`` (non-serial buses; on slcan only ports written through pyserial, see
        `write_some`).
    write_stall_s:
        A serial line whose port took no byte for this long while a transfer was waiting is a dead link (a reader
        that stopped). Judged on a write attempt, so a control loop that was itself delayed does not trip it.
    clock:
        Monotonic clock for the reopen pacing.
    """

    def __init__(
        self,
        bus_kwargs: Optional[dict] = None,
        *,
        bus: Any = None,
        reopen_interval_s: float = 1.0,
        background_reopen: bool = True,
        send_timeout_s: Optional[float] = 0.01,
        write_stall_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        if bus is None and bus_kwargs is None:
            raise ValueError("need bus_kwargs or an open bus")
        self.bus_kwargs = dict(bus_kwargs) if bus_kwargs is not None else None
        self.reopen_interval_s = float(reopen_interval_s)
        self.background_reopen = bool(background_reopen)
        self.send_timeout_s = send_timeout_s
        self.write_stall_s = float(write_stall_s)
        self.max_poll_iterations = 100000
        self._clock = clock
        self.bus_errors = 0
        self.reopen_attempts = 0
        self.reopens = 0
        self.parse_errors = 0        # malformed input lines skipped (the link kept)
        self.last_parse_error = ""
        self.write_timeouts = 0      # pyserial write timeouts (bytes delivered or not: not a link loss)
        self.tx_dropped = 0          # transfers dropped because the previous one was still not written
        self.rx_idle = False         # the last `received` ended because nothing was pending
        self._tx_pending = b""       # unwritten rest of a transfer on a serial line
        self._tx_progress_t = -math.inf   # clock() when the port last took a byte (or had nothing waiting)
        self.link_ok = False
        self.link_reason = "not opened"
        self._owns_bus = bus is None
        self._bus = None
        self._closed = False
        self._last_reopen_try = -math.inf
        self._reopen_lock = threading.Lock()
        self._reopen_thread: Optional[threading.Thread] = None
        self._reopen_result: Optional[tuple] = None
        if bus is not None:
            self._bus = bus
            self._link_up()
        else:
            self._last_reopen_try = self._clock()
            self.reopen_attempts += 1
            try:
                self._bus = open_bus(self.bus_kwargs)
                self._link_up()
            except Exception as exc:
                self.bus_errors += 1
                self._link_down(f"open: {type(exc).__name__}: {exc}")

    @property
    def raw(self):
        """The python-can bus now open (None while the link is down and not yet reopened)."""
        return self._bus

    @property
    def owns_bus(self) -> bool:
        return self._owns_bus

    # ------------------------------------------------------------ link state
    def _link_up(self) -> None:
        self.link_ok = True
        self.link_reason = ""

    def _link_down(self, reason: str) -> None:
        if self.link_ok or reason != self.link_reason:
            log.warning("CAN link down: %s", reason)
        self.link_ok = False
        self.link_reason = reason

    def _drop_bus(self, background: bool = False) -> None:
        bus, self._bus = self._bus, None
        self._tx_pending = b""
        if bus is None:
            return
        if background:
            # a dead bus can take a while to shut down (pyserial 3.5's socket:// close() sleeps 0.3 s): do not
            # stall the control loop for it
            threading.Thread(target=shutdown_bus, args=(bus,), name="can-drop", daemon=True).start()
        else:
            shutdown_bus(bus)

    def _on_bus_error(self, exc: BaseException, where: str) -> None:
        self.bus_errors += 1
        self._link_down(f"{where}: {type(exc).__name__}: {exc}")
        if self._owns_bus:
            self._drop_bus(background=True)

    def _reopen_worker(self) -> None:
        try:
            result = (open_bus(self.bus_kwargs), None)
        except Exception as exc:
            result = (None, exc)
        with self._reopen_lock:
            if self._closed:
                if result[0] is not None:
                    shutdown_bus(result[0])
                return
            self._reopen_result = result

    def _collect_reopen(self) -> None:
        with self._reopen_lock:
            result, self._reopen_result = self._reopen_result, None
        if result is None:
            return
        bus, exc = result
        if bus is not None:
            self._bus = bus
            self.reopens += 1
            self._link_up()
            log.info("CAN link reopened")
        else:
            self.bus_errors += 1
            self._link_down(f"reopen: {type(exc).__name__}: {exc}")

    def ready(self) -> bool:
        """Pick up a finished reopen, start a new one when due. True if a bus is open."""
        if self._closed:
            return False
        if self._bus is not None:
            return True
        if not self._owns_bus:
            return False
        self._collect_reopen()
        if self._bus is not None:
            return True
        if self._reopen_thread is not None and self._reopen_thread.is_alive():
            return False
        now = self._clock()
        if now - self._last_reopen_try < self.reopen_interval_s:
            return False
        self._last_reopen_try = now
        self.reopen_attempts += 1
        if self.background_reopen:
            self._reopen_thread = threading.Thread(target=self._reopen_worker, name="can-reopen", daemon=True)
            self._reopen_thread.start()
            return False
        self._reopen_worker()
        self._collect_reopen()
        return self._bus is not None

    # ------------------------------------------------------------ I/O
    @property
    def tx_backlog(self) -> int:
        """Bytes of a transfer not yet taken by a serial line's port."""
        return len(self._tx_pending)

    def _flush_tx(self, port) -> bool:
        """Write the pending rest of a transfer; True when nothing is left. Raises on an I/O error."""
        if not self._tx_pending:
            return True
        n = write_some(port, self._tx_pending, self.send_timeout_s)
        if n > 0:
            self._tx_pending = self._tx_pending[n:]
            self._tx_progress_t = self._clock()
        return not self._tx_pending

    def _serial_send(self, port, frames: list) -> bool:
        """One transfer to a serial-line (slcan) port, without blocking (see the module doc)."""
        try:
            if not self._flush_tx(port):
                self.tx_dropped += 1
                if self._clock() - self._tx_progress_t > self.write_stall_s:
                    self._on_bus_error(TimeoutError(f"port took no byte for {self.write_stall_s:g} s"),
                                       "write stalled")
                return False
            data = slcan_lines(frames)
            n = write_some(port, data, self.send_timeout_s)
            self._tx_pending = data[n:]
            self._tx_progress_t = self._clock()     # a rest waits from now on
        except Exception as exc:
            if type(exc).__name__ == "SerialTimeoutException":   # pyserial: maybe delivered, see write_some
                self.write_timeouts += 1
                self._tx_pending = b""
                return True
            raise
        return True

    def send(self, frames: list) -> bool:
        """Hand all ``frames`` (one transfer) to the bus; False if they could not be (counted: a bus error takes
        the link down, a transfer dropped behind an unwritten one does not)."""
        if not self.ready():
            return False
        bus = self._bus
        try:
            port = serial_port(bus)
            if port is not None and type(bus).__name__ == "slcanBus" and all(
                    not (m.is_remote_frame or m.is_fd) for m in frames):
                if not self._serial_send(port, frames):
                    return False
            else:
                for m in frames:
                    bus.send(m, timeout=self.send_timeout_s)
        except Exception as exc:  # can.CanError, OSError, serial errors, driver bugs
            self._on_bus_error(exc, "send")
            return False
        if not self.link_ok:
            self._link_up()
        return True

    def received(self, max_frames: int, max_s: float) -> Iterator:
        """The frames pending on the bus, without blocking: at most ``max_frames``, until ``max_s`` of wall time
        have passed (the time the caller spends between two frames counts); what is left is read next time.
        Also writes the unwritten rest of a transfer on a serial line. ``rx_idle`` tells afterwards whether the
        input was read up (nothing pending) rather than cut by the budget.

        A malformed line is counted (``parse_errors``) and skipped; a read error takes the link down and ends the
        iteration."""
        self.rx_idle = False
        if not self.ready():
            return
        bus = self._bus
        port = serial_port(bus)
        serial_line = port is not None     # see `rx_pending`: only recv while input is pending
        if serial_line and self._tx_pending:
            try:
                self._flush_tx(port)
            except Exception as exc:
                self._on_bus_error(exc, "send")
                return
        deadline = time.perf_counter() + max_s
        n = 0
        for _ in range(self.max_poll_iterations):
            if n >= max_frames or time.perf_counter() > deadline:
                break
            if serial_line and not rx_pending(bus):
                self.rx_idle = True
                break
            try:
                msg = bus.recv(timeout=0)
            except Exception as exc:  # can.CanError, OSError, serial errors, parse errors
                if is_parse_error(exc):
                    self.parse_errors += 1
                    self.last_parse_error = f"{type(exc).__name__}: {exc}"
                    discard_bad_line(bus)
                    continue
                self._on_bus_error(exc, "recv")
                return
            if msg is None:
                if serial_line:
                    continue       # a partial line or a transmit ack: the rest of the input may hold frames
                self.rx_idle = True
                break
            n += 1
            yield msg
        if not self.link_ok:
            self._link_up()

    def close(self) -> None:
        """Shut the bus down (only if we opened it) and stop reopening; idempotent."""
        with self._reopen_lock:
            self._closed = True
            result, self._reopen_result = self._reopen_result, None
        if result is not None and result[0] is not None:
            shutdown_bus(result[0])
        th = self._reopen_thread
        if th is not None:
            th.join(timeout=2.0)
        if self._owns_bus:
            self._drop_bus()
        else:
            self._bus = None
        self.link_ok = False
        self.link_reason = "closed"
