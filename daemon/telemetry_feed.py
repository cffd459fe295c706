"""rtd's telemetry and HEARTBEAT (wall time): values of `wire.telemetry.FIELDS` from the loop's parts.

`service(now)` sends HEARTBEAT on every link at telemetry.heartbeat_hz and the telemetry messages
(`wire.telemetry.build` + ESC status of CAN outputs) on the telemetry links at telemetry.rate_hz.
"""
from __future__ import annotations

import math

from daemon.link_set import LinkSet
from daemon.odometry_input import OdometryInput
from daemon.output_set import OutputSet
from daemon.safety import SafetyMachine
from daemon.tick_stats import TickStats
from wire import telemetry
from wire.odometry import REJECT_REASONS


class TelemetryFeed:
    def __init__(self, cfg, t0: float, safety: SafetyMachine, odom: OdometryInput, stats: TickStats,
                 links: LinkSet, outputs: OutputSet):
        self.rate_hz = float(cfg.rate_hz)
        self.heartbeat_hz = float(cfg.heartbeat_hz)
        self.named_value_float = bool(cfg.named_value_float)
        self.t0 = t0
        self.safety, self.odom, self.stats, self.links, self.outputs = safety, odom, stats, links, outputs
        self.sched = None                       # the loop's DeadlineScheduler (wall clock), for overruns
        self.last_cmd = None                    # the thruster commands last sent (ACTUATOR_OUTPUT_STATUS)
        self.next_tel = t0
        self.next_hb = t0
        self._esc_counter = 0
        self.monitor = None                     # the loop's GuaranteeMonitor (breach state)
        self.breach_policy = None               # wire.telemetry.BreachPolicy
        self.autopilot = None                   # AutopilotSession when commands go through RC overrides
        self.companion = False                  # an autopilot is the vehicle: HEARTBEAT as a companion

    def next_due(self) -> float:
        return min(self.next_tel, self.next_hb)

    def service(self, now: float) -> None:
        if now >= self.next_hb:
            self.heartbeat()
            self.next_hb = max(self.next_hb + 1.0 / self.heartbeat_hz, now)
        if now >= self.next_tel:
            self.send(now)
            self.next_tel = max(self.next_tel + 1.0 / self.rate_hz, now)

    def heartbeat(self) -> None:
        sm = self.safety
        self.links.send_all(telemetry.heartbeat_for(int(sm.mode), sm.armed, sm.fault is not None, self.companion))

    def values(self, now: float) -> list:
        F = telemetry.INDEX
        v = [math.nan] * len(telemetry.FIELDS)
        sm, st, od = self.safety, self.stats, self.odom
        out = st.last_out
        if out is not None:
            v[F["t"]] = out.t
            v[F["dist"]], v[F["r_inner"]], v[F["r_outer"]] = out.distance, out.r_inner, out.r_outer
            v[F["yaw_err"]], v[F["yaw_bound"]] = out.yaw_error, out.yaw_bound
            v[F["margin_outer"]], v[F["margin_inner"]] = out.margin_outer, out.margin_inner
            v[F["yaw_margin"]] = out.yaw_margin
            for i, k in enumerate(("d1_x", "d1_y", "d1_z")):
                v[F[k]] = out.d1_hat[i]
            for i, k in enumerate(("d2_p", "d2_q", "d2_r")):
                v[F[k]] = out.d2_hat[i]
            for i, k in enumerate(("e_x", "e_y", "e_z")):
                v[F[k]] = out.z_a1[i]
            for i, k in enumerate(("tau_x", "tau_y", "tau_z", "tau_k", "tau_m", "tau_n")):
                v[F[k]] = out.wrench[i]
            v[F["saturated"]], v[F["guard"]] = float(out.saturated), float(out.guard_active)
        v[F["mode"]] = int(sm.mode)
        v[F["armed"]] = float(sm.armed)
        v[F["rate_hz"]] = st.rate.value
        v[F["tick_us"]] = st.tick_us
        v[F["tick_us_max"]] = st.tick_us_max
        v[F["overruns"]] = self.sched.overruns if self.sched is not None else 0
        v[F["odom_age_s"]] = od.age(now)
        v[F["odom_rate_hz"]] = od.rate.value
        v[F["odom_rx"]] = od.rx
        v[F["rej_total"]] = sum(od.rejected.values())
        for r in REJECT_REASONS:
            v[F["rej_" + r]] = od.rejected[r]
        v[F["bad_frames"]] = self.links.bad_frames
        v[F["time_in_bounds_s"]] = st.time_in_bounds
        v[F["violations"]] = st.violations
        v[F["failsafes"]] = sm.failsafe_count
        v[F["ticks"]] = st.ticks
        v[F["law_ticks"]] = st.law_ticks
        v[F["cmd_tx_errors"]] = self.outputs.failed
        v[F["gcs_clients"]] = self.links.gcs_clients
        v[F["fault"]] = int(sm.fault_code)
        if self.monitor is not None:
            v[F["breach"]] = int(self.monitor.state)
        if self.breach_policy is not None:
            v[F["breach_policy"]] = int(self.breach_policy)
        if self.autopilot is not None:
            v[F["ap_armed"]] = float(self.autopilot.armed(now))
        can = self.outputs.can
        if can:
            v[F["can_link"]] = float(all(o.link_ok for o in can))
            mask, shift = 0, 0
            for o in can:
                mask |= o.esc_fault_mask << shift
                shift += o.n
            v[F["esc_fault_mask"]] = mask
            v[F["esc_status_rx"]] = sum(o.status_rx for o in can)
        return v

    def send(self, now: float) -> None:
        up = now - self.t0
        esc = []
        for o in self.outputs.can:          # ESC status first: it also updates the fault mask
            self._esc_counter += 1
            esc.extend(telemetry.esc_messages(o.esc_report(), int(up * 1e6), self._esc_counter))
        msgs = telemetry.build(self.values(now), int(up * 1e6), int(up * 1e3) & 0xFFFFFFFF,
                               self.last_cmd, self.named_value_float)
        msgs.extend(esc)
        self.stats.tick_us_max = 0.0
        self.links.send_telemetry(msgs)
