"""The rtd control loop: links in, one tick per control period (or per odometry in lockstep), commands out.

Clocks
  wall      deadlines t0 + k/rate_hz on time.perf_counter (`DeadlineScheduler`): a late tick counts an
            overrun and the schedule skips to the next grid point, so it never drifts. Each tick takes
            the latest accepted ODOMETRY. Reference time = time since the arm that started the mission.
  lockstep  a tick on every accepted (or insane) ODOMETRY, reference time = its time_usec. If no
            odometry arrives for freshness_timeout_s (wall), watchdog ticks send neutral every period.
            Split streams (odometry.streams = "split"): the tick's message is the ATTITUDE_QUATERNION
            (time_boot_ms); a position ODOMETRY is taken without a tick.

Each tick: freshness + sanity (`OdometryInput.fault`, then the outputs' faults: CAN link, autopilot not
armed) -> `SafetyMachine.observe` -> (ACTIVE) law step -> breach policy (`GuaranteeMonitor`) -> commands
to every output (neutral unless ACTIVE) -> per-tick log row -> statistics (`TickStats`).

With an ArduPilot autopilot on the vehicle link (odometry.source = "ardupilot" or the rc_override
output) an `AutopilotSession` (daemon.ardupilot) reads its HEARTBEAT and parameters and requests its
streams; an arm is refused while the passthrough is not set up, and (arming.check_funnel) while the
vehicle is outside the funnels of its reference. A reference with frame = "armed_pose" is anchored at
the pose of the first law tick after each arm; its time is the time since that arm, also in lockstep.
Telemetry and HEARTBEAT go out on wall time (`TelemetryFeed`); COMMAND_LONG: `CommandHandler`; missions, guided
targets and hold: `MissionManager` (daemon.mission: protocol in the link service, switch outcomes in `periodic`,
the switch itself in the controller's step); links and
STATUSTEXT: `LinkSet`; outputs: `OutputSet`. `Daemon.from_config` (daemon.assemble) opens links and outputs.
"""
from __future__ import annotations

import gc
import logging
import os
import time


from vehicle.params import ConfigError

from daemon.commands import CommandHandler
from daemon.config import DaemonConfig
from daemon.link_set import LinkSet
from daemon.mission import MissionManager
from daemon.odometry_input import INSANE_TICK, OdometryInput, SourceState
from daemon.output_set import OutputSet
from daemon.ardupilot import AutopilotSession
from daemon.params import MSG_IDS as PARAM_MSG_IDS, ParamService
from daemon.safety import SEV_NOTICE, SEV_WARNING, FaultReport, GuaranteeMonitor, SafetyMachine
from tracking.blf_float import BlfFloatController
from tracking.estimator import EstimatingController
from tracking.reference import is_anchored
from daemon.telemetry_feed import TelemetryFeed
from daemon.tick_stats import LoopErrors, TickStats
from daemon.ticklog import TickLogger
from daemon.tlog import TlogWriter
from runtime.events import dropped as events_dropped, event
from runtime.scheduler import DeadlineScheduler
from wire.mavlink import M, ready_links, wait_readable
from wire.odometry import REJ_TIME
from wire.telemetry import BreachPolicy, Fault

log = logging.getLogger("rtd")
MAX_LOOP_ERRORS = 100            # consecutive internal errors of one part of the loop -> exit 1
SIGNING_OFF_TEXT = "no MAVLink signing key: anyone on the GCS link can arm and command rtd"
# Input is read in bounded batches so that a flood on any link cannot delay a tick (issue 15 item 7):
# each read stops after READ_MAX datagrams or its time budget, never past the tick's deadline, and no
# link is read after the deadline. A batch costs at most READ_MAX * (parse + judge) ~ 1 ms.
# The GCS link also has a quota per control period (GCS_PER_PERIOD datagrams): once spent, it is left out
# of the wait until the next period, so a GCS flood costs rtd a bounded share of the CPU (the rest stays in
# the kernel's buffer or is dropped there). The vehicle link has no quota: its newest odometry matters.
# On the wall clock the vehicle link sheds a backlog: of one read (up to VEHICLE_RAW_MAX datagrams, a
# receive call each) only the newest VEHICLE_KEEP are parsed and judged, the older ones are counted
# (`rx_shed`): the tick wants the newest odometry, and a flood costs receive calls, not parses. In
# lockstep every ODOMETRY is a tick and is answered: nothing is shed.
READ_MAX = {"vehicle": 32, "gcs": 32}
READ_BUDGET_S = {"vehicle": 0.005, "gcs": 0.002}
GCS_PER_PERIOD = 64
VEHICLE_RAW_MAX = 1024
VEHICLE_KEEP = 8


class Daemon:
    """One rtd instance. `run()` blocks until `stop()` (signal handler) and returns the exit status.

    `links` (a `LinkSet`) and `outputs` (the thruster outputs, `daemon.outputs`) are opened by the caller
    (`Daemon.from_config`); the Daemon owns them from then on (closed at the end of `run`, or `close`)."""

    def __init__(self, cfg: DaemonConfig, links: LinkSet, outputs: list, clock=time.perf_counter):
        self.cfg = cfg
        self.clock = clock
        self.period = cfg.period_s
        self.lockstep = cfg.lockstep
        self.ctrl = cfg.make_controller()
        self.neutral = (0.0,) * cfg.vehicle.thrusters.count     # a tuple: sent as is, never written to
        self._float_law = isinstance(self.ctrl, BlfFloatController)
        self._estimating = isinstance(self.ctrl, EstimatingController)   # [estimator]: the law on an estimate
        self._est_rx = -1                       # odom.rx at the estimator's last sample
        self._split = cfg.split                 # odometry.streams = "split": attitude and position streams
        self._latency = cfg.odometry.latency_s  # declared odometry latency: each sample is that much older
        self._est_rx_a = -1                     # split: the attitude stream's rx at the estimator's last sample
        self.safety = SafetyMachine.from_config(cfg.safety, cfg.arming)
        self.odom = OdometryInput.from_config(cfg)
        self.links = links
        links.vehicle.shed_ids = frozenset(self.odom.msg_ids)   # a wall-clock backlog sheds only the odometry stream
        self.outputs = OutputSet(outputs, can_only=(cfg.outputs == ("can",)))
        mode = lambda: self.safety.mode.name.lower()    # noqa: E731
        self.links.mode_name = self.outputs.mode_name = mode
        self.autopilot: AutopilotSession | None = None
        if cfg.ardupilot:
            rc = self.outputs.rc
            self.autopilot = rc[0].session if rc else AutopilotSession.from_config(cfg, links.vehicle)
        for o in self.outputs.rc:
            o.mode = lambda: self.safety.mode
        self.monitor = GuaranteeMonitor.from_config(cfg.safety)
        self.breach_policy = BreachPolicy[cfg.safety.breach_policy.upper()]
        self.anchored = is_anchored(self.ctrl.reference)
        self._anchor_pending = self.anchored
        self.safety.arm_check = self.arm_check
        self.stats = TickStats(self.period)
        self.feed = TelemetryFeed(cfg.telemetry, clock(), self.safety, self.odom, self.stats, links, self.outputs)
        self.commands = CommandHandler(self.safety, cfg.links.source_system, cfg.links.source_component,
                                       self.feed.streams)
        self.feed.last_cmd = self.neutral
        self.feed.monitor, self.feed.breach_policy, self.feed.autopilot = self.monitor, self.breach_policy, \
            (self.autopilot if self.outputs.rc else None)
        self.feed.controller = lambda: self.ctrl                          # RT_RECOVER (recovery restarts)
        self.monitor.controller = self.ctrl                                 # time outside the original funnels
        self.mission = MissionManager(cfg.mission, self.ctrl, self.safety, self.odom, self.stats, links,
                                      cfg.links.source_system, cfg.links.source_component,
                                      limits=cfg.reference_limits)
        self.ticklog = None
        if cfg.log.path:
            try:
                self.ticklog = TickLogger(cfg.log.path, len(self.neutral), cfg.log.segment_rows)
                if not os.access(self.ticklog.path.parent, os.W_OK):
                    raise PermissionError("directory not writable")
            except OSError as e:
                raise ConfigError(f"log.path: cannot write {cfg.log.path}: {getattr(e, 'strerror', None) or e}") from None
        # parameter protocol (daemon.params) and .tlog (daemon.tlog)
        self.params = ParamService(cfg, lambda: self.safety.armed, self.reconfigure, self.links.statustext,
                                   cfg.links.source_system, cfg.links.source_component)
        try:
            self.tlog = TlogWriter.for_config(cfg.log)
        except OSError as e:
            raise ConfigError(f"log.tlog: cannot write next to {cfg.log.path}: {e.strerror or e}") from None
        if self.tlog is not None:
            self.tlog.attach(self.links)
        self.stopping = False
        self.exit_code = 0
        self.final_stats: dict | None = None    # counters() + maxrss_mb, set when run() ends
        self.sched: DeadlineScheduler | None = None
        self.safety_now = 0.0                   # safety-machine time of the last tick (odometry time in lockstep)
        self.errors = LoopErrors()
        self._tick_sent = False
        self._sent_at = 0.0                     # clock() when the last command's send returned
        self._reset_pending = True
        self._arm_reset = True                  # the next law reset starts a new arm episode (GuaranteeMonitor)
        self._mission_start: float | None = None
        self._gcs_quota = GCS_PER_PERIOD
        self._quota_reset = -float("inf")
        self.time_rejected_answers = 0          # lockstep: neutral answers to time-rejected ODOMETRY
        self._gc_start = gc_collections()       # reset when run() has frozen the start-up objects

    @classmethod
    def from_config(cls, cfg: DaemonConfig, clock=time.perf_counter) -> "Daemon":
        """Open the links and outputs of `cfg` (ConfigError naming the key) and build the Daemon on them."""
        from daemon.assemble import open_links, open_outputs
        links = open_links(cfg)
        outputs = []
        try:
            outputs = open_outputs(cfg, links.vehicle)
            return cls(cfg, links, outputs, clock)
        except BaseException:
            for o in outputs:
                o.close()
            links.close()
            raise

    # ---- public -------------------------------------------------------------------------------------
    def stop(self, *_):
        self.stopping = True

    def close(self):
        """Close outputs and links (what `run` does at its end)."""
        if self.ticklog is not None:
            self.ticklog.close()
            self.ticklog = None
        self.params.close()
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None
        self.outputs.close()
        self.links.close()

    def run(self) -> int:
        cfg = self.cfg
        event(log, "started", clock=cfg.loop.clock, rate_hz=cfg.loop.rate_hz, controller=cfg.controller_type,
              output=cfg.output, vehicle=cfg.vehicle_file, config=cfg.source)
        for lk in self.links:
            event(log, "link_open", name=lk.name, url=lk.url, local=lk.local_address,
                  signed=lk.signing is not None)
        self.announce_signing()
        for o in self.outputs.can:
            st = getattr(o.dev, "settings", None)
            kw = dict(st.bus_kwargs) if st is not None else {}
            event(log, "can_open", interface=kw.get("interface", ""), channel=kw.get("channel", ""),
                  node_id=getattr(o.dev, "node_id", 0), link_ok=o.link_ok, reason=o.link_reason,
                  failsafe_on_link_loss=o in self.outputs.failsafe_links)
        for o in self.outputs.rc:
            event(log, "rc_override_open", channels=",".join(map(str, o.channels)), system_id=o.mav.srcSystem,
                  curve=getattr(o, "curve_name", ""))
        self.feed.heartbeat()
        # Everything built so far (modules, model, controller) lives as long as the process: move it out
        # of the cyclic collector's reach so its collections stay short and rare while we run.
        gc.collect()
        gc.freeze()
        self._gc_start = gc_collections()
        try:
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_wall()
        finally:
            self._shutdown()
        return self.exit_code

    def announce_signing(self) -> None:
        """Without a signing key rtd says loudly, once at start, that anyone on the link can command it."""
        if self.cfg.signing.enabled:
            event(log, "signing_on", key_file=self.cfg.signing.key_file, state_file=self.cfg.signing.state_path,
                  vehicle_link=self.cfg.signing.vehicle_link,
                  allow_unsigned=",".join(self.cfg.signing.allow_unsigned) or "none")
            return
        event(log, "signing_off", logging.WARNING, text=SIGNING_OFF_TEXT)
        self.links.statustext(SEV_WARNING, "rtd: " + SIGNING_OFF_TEXT)
        self.feed.greeting = (SEV_WARNING, "rtd: " + SIGNING_OFF_TEXT)     # and to every GCS peer that joins

    # ---- loops --------------------------------------------------------------------------------------
    def iteration_guard(self, fn, *a):
        """Run a non-tick part of an iteration (link input, telemetry/heartbeat/output service).

        An exception is counted and reported (first of a run: event `loop_error` + STATUSTEXT), but sends
        no command: commands go out only from ticks, one per tick, so none is interleaved with live ones.
        Ticks guard themselves (`_tick`: an exception there is a fail-safe)."""
        where = getattr(fn, "__name__", "loop").lstrip("_")
        try:
            fn(*a)
        except Exception as e:
            self._loop_error(where, e)
        else:
            self.errors.ok(where)

    def _loop_error(self, where: str, e: Exception) -> int:
        """Count an internal error of `where` (consecutive per part: a success of another part does not
        reset it); report the first of a run; give up (exit 1) after MAX_LOOP_ERRORS in a row."""
        n = self.errors.failed(where)
        text = f"{type(e).__name__}: {e}"
        if n == 1:
            event(log, "loop_error", logging.ERROR, where=where, error=text, count=self.errors.total)
            if where != "tick":
                self._safe(self.links.statustext, SEV_WARNING, f"rtd: internal error in {where}: {text}")
        if n >= MAX_LOOP_ERRORS and not self.stopping:
            event(log, "giving_up", logging.ERROR, reason=f"{MAX_LOOP_ERRORS} consecutive loop errors",
                  where=where, error=text)
            self.exit_code = 1
            self.stopping = True
        return n

    @staticmethod
    def _safe(fn, *a):
        try:
            fn(*a)
        except Exception:
            pass

    def _run_wall(self):
        clock = self.clock
        self.sched = self.feed.sched = sched = DeadlineScheduler(self.period, clock())
        while not self.stopping:
            # wait for the deadline, serving the links meanwhile
            while not self.stopping:
                now = clock()
                rem = sched.deadline - now
                if rem <= 0:
                    break
                if wait_readable(self.readable_links(), rem):
                    self.iteration_guard(self.service_links, False, sched.deadline)
            if self.stopping:
                break
            # no read after the deadline: the tick takes the latest odometry read before it
            self.iteration_guard(self.tick_wall, sched.deadline)
            self.iteration_guard(self.periodic)
            sched.advance(clock())

    def _run_lockstep(self):
        clock = self.clock
        wd_next = None
        while not self.stopping:
            now = clock()
            timeout = min(self.period, max(0.0, self.feed.next_due() - now))
            ready = ready_links(self.readable_links(), timeout)
            if ready:                   # only the links select reported: no empty (EAGAIN) read of the others
                self.iteration_guard(self.service_links, True, None, ready)
            now = clock()
            if self.odom.stale(now):
                if wd_next is None or now >= wd_next:
                    self.iteration_guard(self.watchdog_tick)
                    wd_next = now + self.period
            else:
                wd_next = None
            self.iteration_guard(self.periodic)

    # ---- input --------------------------------------------------------------------------------------
    def readable_links(self) -> list:
        """The links to wait on: all, but the GCS link only while its quota of this period lasts."""
        now = self.clock()
        if now >= self._quota_reset:
            self._gcs_quota = GCS_PER_PERIOD
            self._quota_reset = now + self.period
        if self._gcs_quota > 0 or self.links.gcs is None:
            return self.links.all
        return [self.links.vehicle]

    def service_links(self, tick_on_odometry: bool, deadline: float | None = None, ready=None):
        """Read every link once, in a bounded batch (`READ_MAX`, `READ_BUDGET_S`, and never past `deadline`:
        a link whose turn comes after the deadline is not read): ODOMETRY of the vehicle link to
        `on_odometry`, COMMAND_LONG to `on_command`. `ready` (lockstep: what select returned): only those
        links are read; a datagram reaching another one after the select is read in the next iteration."""
        vlink = self.links.vehicle
        odom_ids, tick_id = self.odom.msg_ids, self.odom.tick_msg_id
        source, autopilot = self.odom.source, self.autopilot
        for lk in self.links if ready is None else ready:
            budget = READ_BUDGET_S.get(lk.name, 0.002)
            if deadline is not None:
                budget = min(budget, deadline - self.clock())
                if budget <= 0:
                    return
            n_max = READ_MAX.get(lk.name, 32)
            gcs = lk is self.links.gcs
            if gcs:
                n_max = min(n_max, self._gcs_quota)
                if n_max <= 0:
                    continue
                d0 = lk.rx_datagrams
            t0 = self.clock()
            if lk is vlink and not tick_on_odometry:
                pairs = lk.read_peers(VEHICLE_RAW_MAX, budget, keep_last=VEHICLE_KEEP)
            elif lk is vlink:           # lockstep: the read ends with the tick's message (no empty receive)
                pairs = lk.read_peers(n_max, budget, stop_after=tick_id)
            else:
                pairs = lk.read_peers(n_max, budget)
            if gcs:
                self._gcs_quota -= lk.rx_datagrams - d0 + (lk.rx_datagrams == d0)
            if not pairs:
                continue
            rx = self.clock()
            backlog = lk is vlink and self.odom.read_backlog(rx, sum(1 for _, m in pairs if m.get_msgId() == tick_id))
            span, n = rx - t0, len(pairs)
            for i, (peer, m) in enumerate(pairs):
                mid = m.get_msgId()
                if lk is vlink:
                    if autopilot is not None:
                        autopilot.on_message(m, rx)
                    if mid in odom_ids:
                        if source is not None:
                            m = source.on_message(m)          # ArduPilot: a joined ODOMETRY or None
                            if m is None:
                                continue
                        # its own receipt estimate: spread over the read, in read order (not the batch's end)
                        self.on_odometry(m, receipt_time(t0, span, i, n), backlog, tick_on_odometry, t0)
                        continue
                if mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
                    self.on_command(lk, m, peer)
                elif mid in PARAM_MSG_IDS:
                    self.params.on_message(lk, m)
                elif self.mission.handles(m):
                    self._mission_call(self.mission.on_message, lk, m, rx)

    def _mission_call(self, fn, *a):
        """Mission protocol work (daemon.mission): an exception is a counted loop error, never a tick's."""
        try:
            return fn(*a)
        except Exception as e:
            self._loop_error("mission", e)
            return None

    def on_odometry(self, m, rx: float, backlog: bool = False, tick: bool = False,
                    read_t0: float | None = None) -> tuple[bool, bool]:
        """One ODOMETRY of the vehicle link; with `tick` (lockstep) an accepted or insane one runs a tick.
        Returns (accepted, insane) of `OdometryInput.on_message`. `read_t0`: when the read that returned it
        started (default `rx`): a tick's answer time counts from there (`TickStats.answered`).

        Lockstep: every ODOMETRY the source sent is answered once. One rejected for its time_usec (duplicate,
        out of order, an unconfirmed time base) runs no tick (it says nothing about the state) but is
        answered with neutral and its time_usec, so the SITL does not wait out its timeout."""
        accepted, insane = self.odom.on_message(m, rx, backlog)
        if self.odom.take_reset_request():
            self._reset_pending = True
        if tick and self._split:
            if not self.odom.last_is_tick:   # split: a position sample; the tick comes with the attitude's
                return accepted, insane
            usec = int(m.time_boot_ms) * 1000  # ATTITUDE_QUATERNION: its time on the source clock
        else:
            usec = m.time_usec if tick else 0
        if tick and accepted:
            self.safety_now = usec * 1e-6
            self._tick(self.safety_now, self.safety_now, usec)
            self.stats.answered(rx if read_t0 is None else read_t0, self._sent_at)
        elif tick and insane:
            self._tick(self.safety_now, None, usec)
            self.stats.answered(rx if read_t0 is None else read_t0, self._sent_at)
        elif tick and self.odom.last_rejected == REJ_TIME:
            self.time_rejected_answers += 1
            self._safe(self._send, self.neutral, usec, False)
        return accepted, insane

    def on_command(self, lk, m, peer=None):
        """A COMMAND_LONG from `peer` on `lk`: handled if addressed to rtd; the ACK goes to the sender only.
        With signing, the stream timestamps are saved first: a restart cannot accept a replay of it. Hold and
        mission start go to daemon.mission (answered when the controller has switched)."""
        if not self.commands.addressed_to_us(m):
            self.commands.handle(m, self.safety_now, lk.name, peer)      # counts the ignored command
            return
        if lk.signing is not None:
            self.links.save_signing(force=True)
        if self._mission_call(self.mission.on_command, lk, m):
            return
        r = self.commands.handle(m, self.safety_now, lk.name, peer)
        if r is None:
            return
        self._emit(r.events)
        lk.send_to(peer, r.ack)
        if r.request is not None:
            self.feed.send_one(lk, peer, r.request, self.clock())

    def tick_wall(self, deadline: float):
        """The wall-clock tick at `deadline` (latest accepted odometry)."""
        self.safety_now = deadline
        self._tick(deadline, deadline, self.odom.last_time_usec or 0)

    def watchdog_tick(self):
        """A tick without law (lockstep: no odometry for the freshness timeout): neutral, fault checks."""
        self.stats.watchdog_ticks += 1
        self._tick(self.safety_now, None, self.odom.last_time_usec or 0)

    def _tick(self, safety_now: float, t_ref: float | None, answer_usec: int):
        """One control tick. t_ref None: an insane-odometry or watchdog tick (no law).

        Any exception in the tick is a fail-safe (reason `internal error: <type>`, fault code 7): neutral is
        sent in this tick if its command has not gone out yet, otherwise from the next tick on (one command
        per tick, never a live one followed by a neutral one)."""
        self._tick_sent = False
        try:
            self._tick_body(safety_now, t_ref, answer_usec)
        except Exception as e:
            self._tick_error(safety_now, answer_usec, e)
        else:
            self.errors.ok("tick")

    def _tick_error(self, safety_now: float, answer_usec: int, e: Exception):
        n = self._loop_error("tick", e)
        events = []
        try:
            events = self.safety.observe(safety_now, FaultReport(Fault.INTERNAL,
                                                                 f"internal error: {type(e).__name__}: {e}"))
            self._prepare(events)
        except Exception:
            pass
        if not self._tick_sent:
            self._safe(self._send, self.neutral, answer_usec, False)
        self.stats.ticks += 1
        if events:
            self._safe(self._announce, events)
        elif n == 1:
            self._safe(self.links.statustext, SEV_WARNING, f"rtd: internal error in tick: {type(e).__name__}: {e}")

    def _tick_body(self, safety_now: float, t_ref: float | None, answer_usec: int):
        c0 = self.clock()
        sm = self.safety
        fault = self.odom.fault(c0) if t_ref is not None else (self.odom.fault(c0) or INSANE_TICK)
        if fault is None:
            fault = self.outputs.link_fault(c0)
        events = sm.observe(safety_now, fault)
        self._prepare(events)
        cmd = self.neutral
        out = None
        if sm.output_enabled:
            if self._reset_pending:
                self.ctrl.reset()
                # [estimator] (reset with the law): restart it from the newest sample of each stream at its own
                # time, even one the last law tick took (not from an older position stamped at this tick)
                self._est_rx = self._est_rx_a = -1
                self.monitor.reset(arm=self._arm_reset)   # a recovery keeps the episode's outside time
                self._reset_pending = self._arm_reset = False
                self.mission.on_controller_reset()     # re-plans a run-time reference from the pose now
            arm_tick = self._mission_start is None      # the first law tick after an arm: its pose is the arm pose
            if self._mission_start is None:
                self._mission_start = t_ref
            t = t_ref if (self.lockstep and not self.anchored) else t_ref - self._mission_start
            try:
                # the float law takes tuples (no arrays on the tick's path); the rare ticks that hand the pose
                # to a mission, an anchor or a reference switch, and the other laws, take arrays
                if self._float_law and not (arm_tick or self._anchor_pending or self.ctrl.switch_pending):
                    eta, nu = self.odom.state_f()
                else:
                    eta, nu = self.odom.state()
                if arm_tick:
                    self.mission.on_arm(eta)           # origin of missions / guided targets in the armed-pose frame
                if self._anchor_pending and is_anchored(self.ctrl.reference):   # not once a mission replaced it
                    self.ctrl.reference.anchor(eta)
                    self._anchor_pending = False
                    event(log, "reference_anchored", x=float(eta[0]), y=float(eta[1]), z=float(eta[2]),
                          psi=float(eta[5]))
                if self._split:
                    out = self._step_split(t, c0, eta, nu)
                elif self._estimating:
                    # a sample is new when an ODOMETRY was accepted since the last tick (not when its values
                    # differ: a vehicle at rest repeats them); it was taken its age ago (wall clock) or at t
                    # (lockstep: the tick is the sample's), so the estimator corrects it at its own time
                    # (less the declared odometry.latency_s: in lockstep the tick's time is the sample's
                    # measurement time, so the plant, and the law's now, is that much later)
                    fresh = self.odom.rx != self._est_rx
                    self._est_rx = self.odom.rx
                    if self.lockstep:
                        t_s, t = t, t + self._latency
                    else:
                        t_s = t - max(0.0, c0 - self.odom.last_rx) - self._latency
                    out = self.ctrl.step_sample(t, fresh, t_s, eta, nu)
                else:
                    out = self.ctrl.step(t, eta, nu)
                cmd = out.command.tolist()          # floats from here on: check, bound, send
                tot = sum(cmd)                      # NaN if any is NaN or infinite
                mx = max(map(abs, cmd))
                if out.nonfinite or tot - tot != 0.0 or not mx <= 1e300:
                    raise FloatingPointError("non-finite law output")
                if mx > 1.0:
                    cmd = [-1.0 if v < -1.0 else 1.0 if v > 1.0 else v for v in cmd]
            except Exception as e:
                out = None
                cmd = self.neutral
                event(log, "law_exception", logging.ERROR, error=f"{type(e).__name__}: {e}")
                more = sm.observe(safety_now, FaultReport(Fault.LAW, f"law exception: {type(e).__name__}"))
                self._prepare(more)
                events = events + more
        live = out is not None
        if live:
            breach = self.monitor.observe(safety_now, out)
            if breach is not None:
                event(log, "breach", logging.ERROR, text=breach.text, policy=self.breach_policy.name.lower(),
                      state=self.monitor.state.name.lower())
                more = sm.apply_breach(breach, self.breach_policy)
                self._prepare(more)
                events = events + more
                if not sm.output_enabled:          # neutral / disarm: this tick's command is neutral already
                    cmd = self.neutral
        c1 = self.clock()          # tick time: up to the send (a send can yield the CPU to the woken peer)
        self._send(cmd, answer_usec, live and sm.output_enabled)         # commands first, then words
        if events:
            self._announce(events)
        # bookkeeping (after the commands left)
        st = self.stats
        st.ticks += 1
        if live:
            st.law_tick(out)
            if self.ticklog is not None:
                self.ticklog.append(out, *self.odom.state_f())
        st.timed(c0, c1)

    def _step_split(self, t: float, c0: float, eta, nu):
        """The law's step on split streams (the estimator is on): each stream's newest sample, if new since
        the last tick, corrects its axes at its own time (PARTS_ROTATION / PARTS_TRANSLATION): in lockstep
        the attitude's is the tick's t and the position's t minus their source-time gap; on the wall
        clock each is t minus its age. A declared odometry.latency_s makes each sample that much older:
        in lockstep the law's now is t + latency (the plant's time), on the wall clock the samples' times
        move back by it."""
        att, pos = self.odom.att, self.odom.pos
        fresh_a, fresh = att.rx != self._est_rx_a, pos.rx != self._est_rx
        self._est_rx_a, self._est_rx = att.rx, pos.rx
        lat = self._latency
        if self.lockstep:
            t_a = t
            t_s = t - max(0.0, (att.last_time_usec - pos.last_time_usec) * 1e-6)
            t = t + lat
        else:
            t_a = t - max(0.0, c0 - att.last_rx) - lat
            t_s = t - max(0.0, c0 - pos.last_rx) - lat
        return self.ctrl.step_sample(t, fresh, t_s, eta, nu, (fresh_a, t_a))

    def _send(self, cmd, answer_usec: int, live: bool):
        self.feed.last_cmd = cmd
        self._tick_sent = True
        self.outputs.send(cmd, answer_usec, live)
        self._sent_at = self.clock()

    # ---- events, periodic work ------------------------------------------------------------------------
    def _emit(self, events):
        self._prepare(events)
        self._announce(events)

    def _prepare(self, events):
        for ev in events:
            if ev.reset:
                self._reset_pending = True
                if ev.kind == "armed":
                    self._mission_start = None
                    self._anchor_pending = self.anchored
                    self._arm_reset = True

    # ---- arm conditions ----------------------------------------------------------------------------------
    def arm_check(self, now: float) -> str | None:
        """Why an arm must be refused now (SafetyMachine.arm_check), or None: the autopilot's passthrough
        and GCS sysid (rc_override output), then the error against the funnels at t = 0 of the mission."""
        if self.outputs.rc and self.autopilot is not None:
            why = self.autopilot.arm_refusal(self.clock())
            if why is not None:
                return why
        if self.cfg.arming.check_funnel:
            return self.funnel_refusal()
        return None

    def funnel_refusal(self) -> str | None:
        """The vehicle's error at the start of the mission, if an arm now would put it outside the shell (beyond
        the outer radius or inside the inner sphere: the law's feasibility condition) or the yaw funnel
        (None: inside, or no odometry yet: the health check speaks then)."""
        if self.odom.last is None:
            return None
        eta, _ = self.odom.state()
        ref = self.ctrl.reference
        if is_anchored(ref):
            ref, t = ref.anchored_at(eta), 0.0
        else:
            t = self.odom.last_time_usec * 1e-6 if (self.lockstep and not self.anchored) else 0.0
        rep = self.ctrl.report(t, eta, ref.sample(t))
        if not rep.distance < rep.r_outer:
            return (f"distance to the reference {rep.distance:.2f} m is outside the outer radius "
                    f"{rep.r_outer:.2f} m by {rep.distance - rep.r_outer:.2f} m")
        if not rep.distance > rep.r_inner:
            return (f"distance to the reference {rep.distance:.2f} m is inside the inner sphere {rep.r_inner:.2f} m "
                    f"by {rep.r_inner - rep.distance:.2f} m: the law needs the error inside its shell at the start "
                    f"(the barrier would demand full thrust outward); start the reference at least that far "
                    f"away, e.g. its first point ahead of the vehicle")
        if not abs(rep.yaw_error) < rep.yaw_bound:
            return (f"yaw error {rep.yaw_error:+.3f} rad is outside the yaw funnel +-{rep.yaw_bound:.3f} rad "
                    f"by {abs(rep.yaw_error) - rep.yaw_bound:.3f} rad")
        return None

    def _announce(self, events):
        for ev in events:
            level = logging.WARNING if ev.severity <= 4 else logging.INFO
            event(log, ev.kind, level, text=ev.text, mode=self.safety.mode.name.lower(),
                  failsafes=self.safety.failsafe_count)
            self.links.statustext(ev.severity, "rtd: " + ev.text)

    def periodic(self):
        """Link upkeep, HEARTBEAT and telemetry when due, output service, CAN link reports."""
        self.links.maintain()
        now = self.clock()
        if self.autopilot is not None:
            self.autopilot.service(now)
        src = self.odom.source
        if src is not None:
            ch = src.state_change()
            if ch is not None:
                event(log, "odometry_source", state=ch)
                self.links.statustext(SEV_WARNING if ch != SourceState.STREAMING else SEV_NOTICE, "rtd: " + ch)
        outage = self.odom.outage
        if outage is not None and outage.notices:     # position uncertain / back (docs/daemon.md, Position outage)
            for warning, text in outage.notices:
                self.links.statustext(SEV_WARNING if warning else SEV_NOTICE, text)
            outage.notices.clear()
        self.feed.service(now)
        self.params.service()
        self._mission_call(self.mission.service, now)
        for o in self.outputs.can:      # what rtd's NodeStatus / ArmingStatus say (daemon.outputs.node_state)
            o.report_state(self.safety.mode, self.safety.fault_code, self.safety.armed)
        self.outputs.service(now)
        if self.outputs.can:
            self.outputs.check_can(self.links.statustext)

    def telemetry_values(self, now: float) -> list:
        return self.feed.values(now)

    # ---- shutdown -----------------------------------------------------------------------------------
    def counters(self) -> dict:
        """End-of-run statistics (keys: docs/daemon.md, `rtd --stats`)."""
        p50, p99 = self.stats.percentiles()
        st, od = self.stats, self.odom
        a50, a99 = self.stats.answer_percentiles()
        c = {"tick_us_p50": p50, "tick_us_p99": p99, "answer_us_p50": a50, "answer_us_p99": a99,
             "ticks": st.ticks, "law_ticks": st.law_ticks, "watchdog_ticks": st.watchdog_ticks}
        c.update(od.counters())
        c["time_rejected_answers"] = self.time_rejected_answers
        c["gc_collections"] = [n - n0 for n, n0 in zip(gc_collections(), self._gc_start)]
        c.update(self.links.counters())
        c["commands"] = self.commands.counters()
        c.update({
            "overruns": self.sched.overruns if self.sched else 0,
            "skipped": self.sched.skipped if self.sched else 0,
            "failsafes": self.safety.failsafe_count, "violations": st.violations,
            "loop_errors": self.errors.total, "loop_errors_by": dict(self.errors.by_part),
            "log_dropped": events_dropped(),
            "time_in_bounds_s": round(st.time_in_bounds, 6),
            "outputs": self.outputs.counters(),
            "params": self.params.counters(),
            "breach_policy": self.breach_policy.name.lower(),
        })
        if self.tlog is not None:
            c["tlog"] = self.tlog.counters()
        if self.autopilot is not None:
            c["autopilot"] = self.autopilot.counters()
        return c

    def reconfigure(self, cfg: DaemonConfig, ctrl) -> None:
        """Take a configuration accepted by the parameter service into effect (disarmed only; `ctrl` is its
        controller, built off the loop): law, safety limits, loop rate. Counters and links are kept."""
        self.cfg, self.ctrl = cfg, ctrl
        self._float_law = isinstance(ctrl, BlfFloatController)
        self._estimating = isinstance(ctrl, EstimatingController)
        self._latency = cfg.odometry.latency_s
        self.mission.ctrl = self.monitor.controller = ctrl     # run-time references switch the law now in use
        self._reset_pending = True
        self.period = self.stats.period = cfg.period_s
        self.safety.recovery_s = cfg.safety.recovery_s
        self.odom.reconfigure(cfg)
        s = self.sched
        if s is not None and s.period != self.period:      # continue from the current deadline, new grid
            s.t0, s.k, s.period = s.deadline, 0, self.period

    def _shutdown(self):
        for _ in range(3):
            self._send(self.neutral, self.odom.last_time_usec or 0, False)
        self.links.statustext(SEV_NOTICE, "rtd: stopping, neutral thrust sent")
        import resource
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        self.final_stats = dict(self.counters(), maxrss_mb=round(rss, 1))
        event(log, "stopped", neutral_sent=True, maxrss_mb=round(rss, 1), **_flat(self.counters()))
        self.close()


def gc_collections() -> list[int]:
    """Collections of the cyclic garbage collector so far, per generation (0, 1, 2)."""
    return [g["collections"] for g in gc.get_stats()]


def receipt_time(t0: float, span: float, i: int, n: int) -> float:
    """Receipt estimate of message `i` of the `n` one read returned: the read started at `t0` and took
    `span`; the messages came out in order, so message i is placed at t0 + span * (i + 1) / n."""
    return t0 + span * (i + 1) / n


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out
