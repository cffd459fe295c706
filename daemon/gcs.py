"""rtd's service to ground-station clients: telemetry per client at the rate it asked for.

Each served GCS peer (a ``udpin`` client of the GCS link, or the one peer of another transport) has its
own interval per telemetry message: `telemetry.rate_hz` by default, changed by the client with
MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id, param2 interval in us: -1 off, 0 default, else at most
`MAX_RATE_HZ`), and one message on demand with MAV_CMD_REQUEST_MESSAGE. Only rtd's telemetry messages
(`STREAM_IDS`) can be set; anything else is DENIED. The table is bounded by the link's client table
(`links.max_gcs_clients`): a peer that is no longer served loses its settings. No I/O here: the telemetry
feed asks `due(peer, now)` which messages to send it.
"""
from __future__ import annotations

import math

from wire.mavlink import M

MAX_RATE_HZ = 50.0
EPS_S = 1e-6                      # a service call this close before a grid point is on it (float rounding)
#: rtd's telemetry messages whose rate a client may set (HEARTBEAT goes at telemetry.heartbeat_hz to all)
STREAM_IDS = (M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY, M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
              M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, 291, 290)     # 291 ESC_STATUS, 290 ESC_INFO
REQUESTABLE_IDS = STREAM_IDS + (M.MAVLINK_MSG_ID_HEARTBEAT,)


class GcsStreams:
    """Per-peer message intervals. Due times lie on one grid per interval (multiples of it since `t0`), so
    peers at the same rate are served at the same instants, from one message set."""

    def __init__(self, default_rate_hz: float, t0: float = 0.0):
        self.t0 = float(t0)
        self.default_interval = 1.0 / float(default_rate_hz)
        self._interval: dict = {}          # peer -> {msg_id: interval_s (0: off)}
        self._next: dict = {}              # peer -> {msg_id: next due time}
        self.interval_sets = 0

    def interval(self, peer, msg_id: int) -> float:
        return self._interval.get(peer, {}).get(msg_id, self.default_interval)

    def set_interval(self, peer, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL from `peer`: the MAV_RESULT."""
        if msg_id not in STREAM_IDS or interval_us != interval_us:       # NaN
            return M.MAV_RESULT_DENIED
        if interval_us == -1:
            iv = 0.0
        elif interval_us == 0:
            iv = self.default_interval
        elif interval_us > 0:
            iv = max(float(interval_us) * 1e-6, 1.0 / MAX_RATE_HZ)
        else:
            return M.MAV_RESULT_DENIED
        self._interval.setdefault(peer, {})[msg_id] = iv
        self._next.get(peer, {}).pop(msg_id, None)
        self.interval_sets += 1
        return M.MAV_RESULT_ACCEPTED

    def due(self, peer, now: float) -> set:
        """Message ids due for `peer` at `now` (and schedule their next time)."""
        nxt = self._next.setdefault(peer, {})
        ivs = self._interval.get(peer, {})
        out = set()
        for mid in STREAM_IDS:
            iv = ivs.get(mid, self.default_interval)
            if iv <= 0:
                continue
            t = nxt.get(mid)
            if t is None or now + EPS_S >= t:
                out.add(mid)
                nxt[mid] = self.t0 + (math.floor((now + EPS_S - self.t0) / iv) + 1) * iv
        return out

    def known(self, peer) -> bool:
        return peer in self._next

    def next_due(self) -> float:
        return min((t for d in self._next.values() for t in d.values()), default=float("inf"))

    def forget_except(self, peers) -> None:
        """Drop the settings of peers no longer served (bounded by the link's client table)."""
        keep = set(peers)
        for table in (self._interval, self._next):
            for p in [p for p in table if p not in keep]:
                del table[p]

    @property
    def peers(self) -> int:
        return len(self._next)
