"""Thruster commands over CAN for `rt-sitl serve --commands can`: the SITL's side of the ESC bus.

`CanCommandPort` puts the emulated ESCs (`sitl.can_esc.EmulatedEscs`) on a CAN bus the daemon reaches:

* ``transport="slcan"`` (default): a `sitl.slcan_server.SlcanServer` on 127.0.0.1 (ephemeral port unless
  given); the daemon connects with ``[can] interface = "slcan"``, ``channel = "socket://127.0.0.1:PORT"``.
* ``transport="socketcan"``: a python-can SocketCAN bus on ``channel`` (e.g. ``vcan0``) shared with the
  daemon (where ``ip link add dev vcan0 type vcan`` works).

Per SITL step the server calls `drain` (decode what arrived), `wait_answer` (lockstep: block until the
RawCommand transfer answering the ODOMETRY just sent has been decoded), and `publish_status` (the ESCs'
``esc.Status`` frames that are due, on the **wall** clock, carrying the plant's actual thrust in the
current model). `capture` keeps every frame received from the daemon (id, data, arrival time) for
`save_capture` (tests decode them with dronecan's own parser).
"""
from __future__ import annotations

import time

import numpy as np

from sitl.can_esc import EmulatedEscs

TRANSPORTS = ("slcan", "socketcan")


class CanCommandPort:
    def __init__(self, n_thrusters: int, transport: str = "slcan", channel: str = "", port: int = 0,
                 esc_node_id: int = 60, accept_from: int | None = 10, status_rate_hz: float = 20.0,
                 max_thrust_n: float = 50.0, capture: bool = False, clock=time.perf_counter):
        if transport not in TRANSPORTS:
            raise ValueError(f"transport: expected one of {', '.join(TRANSPORTS)}, got {transport!r}")
        self.transport = transport
        self.clock = clock
        self.escs = EmulatedEscs(n_thrusters, node_id=esc_node_id,
                                 accept_from=None if not accept_from else {int(accept_from)},
                                 status_rate_hz=status_rate_hz, max_thrust_n=max_thrust_n)
        self.server = None
        self.bus = None
        if transport == "slcan":
            from sitl.slcan_server import SlcanServer
            self.server = SlcanServer(port=port).start()
            self._recv_raw, self._send_raw = self.server.recv, self.server.send
        else:
            import can
            if not channel:
                raise ValueError("socketcan: a channel (e.g. vcan0) is needed")
            self.bus = can.Bus(interface="socketcan", channel=channel)
            self._recv_raw, self._send_raw = self.bus.recv, self._bus_send
        self.channel = channel
        self.capture = bool(capture)
        self._cap_t: list[float] = []
        self._cap_id: list[int] = []
        self._cap_flags: list[int] = []
        self._cap_data: list[bytes] = []
        self.capture_max = 2_000_000
        self.status_send_failures = 0
        self.t_cmd: float | None = None          # clock() when the last RawCommand was decoded

    # ---- info ---------------------------------------------------------------------------------------
    def info(self) -> dict:
        if self.server is not None:
            return {"can_transport": "slcan", "can_port": self.server.port, "can_url": self.server.url}
        return {"can_transport": "socketcan", "can_channel": self.channel}

    def wait_open(self, timeout_s: float) -> bool:
        """slcan: until the daemon has connected and opened the channel. socketcan: True."""
        if self.server is None:
            return True
        return self.server.wait_open(timeout_s)

    # ---- receive ------------------------------------------------------------------------------------
    def _bus_send(self, msg):
        try:
            self.bus.send(msg, timeout=0.01)
            return True
        except Exception:
            return False

    def _recv(self, timeout):
        m = self._recv_raw(timeout)
        if m is not None and self.capture and len(self._cap_t) < self.capture_max:
            self._cap_t.append(float(getattr(m, "timestamp", 0.0) or 0.0))
            self._cap_id.append(int(m.arbitration_id))
            self._cap_flags.append(int(bool(m.is_extended_id)) | int(bool(m.is_remote_frame)) << 1
                                   | int(bool(getattr(m, "is_fd", False))) << 2)
            self._cap_data.append(bytes(m.data))
        return m

    def _feed(self, m) -> bool:
        got = self.escs.feed(m, self.clock())
        if got:
            self.t_cmd = self.escs.latest_commands()[1]
        return got

    def drain(self, max_frames: int = 10000) -> int:
        """Decode every frame already received (non-blocking, bounded). Returns RawCommands accepted."""
        n = 0
        for _ in range(max_frames):
            m = self._recv(0)
            if m is None:
                break
            n += self._feed(m)
        return n

    @property
    def seq(self) -> int:
        return self.escs.latest_commands()[2]

    def wait_answer(self, after_seq: int, timeout_s: float, max_frames: int = 10000) -> bool:
        """Lockstep handshake: block until a RawCommand with sequence > after_seq has been decoded (bounded
        by timeout_s and max_frames)."""
        deadline = self.clock() + timeout_s
        for _ in range(max_frames):
            if self.seq > after_seq:
                return True
            left = deadline - self.clock()
            if left <= 0:
                break
            m = self._recv(left)
            if m is not None:
                self._feed(m)
        return self.seq > after_seq

    def wait_until(self, t_end: float, max_frames: int = 100000) -> int:
        """Realtime pacing: decode frames as they arrive until clock() >= t_end. Returns RawCommands."""
        n = 0
        for _ in range(max_frames):
            left = t_end - self.clock()
            if left <= 0:
                break
            m = self._recv(left)
            if m is not None:
                n += self._feed(m)
        return n

    def commands(self) -> np.ndarray:
        return self.escs.latest_commands()[0]

    # ---- transmit -----------------------------------------------------------------------------------
    def publish_status(self, thrust) -> int:
        """Send the esc.Status frames that are due now (wall clock). Returns frames sent."""
        frames = self.escs.status_frames(time.monotonic(), thrust)
        for m in frames:
            if not self._send_raw(m):
                self.status_send_failures += 1
        return len(frames)

    # ---- results ------------------------------------------------------------------------------------
    def stats(self) -> dict:
        d = dict(self.escs.counters())
        d["last_transfer_id"] = self.escs.last_transfer_id
        d["status_send_failures"] = self.status_send_failures
        if self.server is not None:
            s = self.server
            d.update(connections=s.connections, disconnects=s.disconnects, frames_from_client=s.frames_from_client,
                     frames_to_client=s.frames_to_client, dropped_to_client=s.dropped_to_client,
                     bad_lines=s.bad_lines, rx_overflow=s.rx_overflow)
        d.update(self.info())
        return d

    def save_capture(self, path) -> None:
        """Frames received from the daemon: t (arrival, time.monotonic), id, flags (bit 0 extended, 1 remote,
        2 FD), dlc, data (n x 8, zero padded)."""
        n = len(self._cap_t)
        data = np.zeros((n, 8), dtype=np.uint8)
        dlc = np.zeros(n, dtype=np.int64)
        for i, b in enumerate(self._cap_data):
            b = b[:8]
            data[i, :len(b)] = np.frombuffer(b, dtype=np.uint8)
            dlc[i] = len(b)
        np.savez_compressed(path, t=np.array(self._cap_t), id=np.array(self._cap_id, dtype=np.int64),
                            flags=np.array(self._cap_flags, dtype=np.int64), dlc=dlc, data=data)

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:
                pass


def load_capture(path) -> list:
    """A saved capture as a list of can.Message (timestamp = arrival time)."""
    import can
    with np.load(path) as z:
        t, ids, flags, dlc, data = z["t"], z["id"], z["flags"], z["dlc"], z["data"]
    return [can.Message(timestamp=float(t[i]), arbitration_id=int(ids[i]), is_extended_id=bool(flags[i] & 1),
                        is_remote_frame=bool(flags[i] & 2), is_fd=bool(flags[i] & 4),
                        data=bytes(data[i, :dlc[i]]), dlc=int(dlc[i])) for i in range(len(t))]
