"""COMMAND_LONG handling of rtd: what to answer (COMMAND_ACK, to the sender only) and which safety events
to announce.

Addressing: rtd acts only on a command whose (target_system, target_component) is exactly its own
(links.source_system, links.source_component). A broadcast (target_system 0 or target_component 0) is
the autopilot's business: ignored silently, whatever the command (an "arm" meant for the autopilot must
not arm rtd; an unknown one must not draw an UNSUPPORTED that contradicts the autopilot's answer), and
counted (`ignored["broadcast"]`). Commands for another (system, component) are ignored and counted
(`ignored["other_target"]`).

Commands of rtd: MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arm, param2 21196 forces it; 0 disarm; anything
else DENIED; an arm that the safety machine refuses is TEMPORARILY_REJECTED), MAV_CMD_SET_MESSAGE_INTERVAL
and MAV_CMD_REQUEST_MESSAGE on rtd's telemetry messages (`daemon.gcs`); every other command addressed to
rtd is UNSUPPORTED. MAV_CMD_NAV_LOITER_UNLIM (hold) and MAV_CMD_MISSION_START addressed to rtd never reach this
handler: the loop gives them to daemon.mission first. No I/O: the loop sends the ACK to the sender and announces the events.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

from daemon.gcs import REQUESTABLE_IDS, GcsStreams
from daemon.safety import Event, SafetyMachine
from runtime.events import event
from wire.mavlink import M

log = logging.getLogger("rtd")
FORCE_MAGIC = 21196.0
IGNORED = ("broadcast", "other_target")


@dataclass
class CommandOutcome:
    ack: object                                  # the COMMAND_ACK, for the sender only
    events: list[Event] = field(default_factory=list)   # safety events to apply and announce
    request: int | None = None                   # MAV_CMD_REQUEST_MESSAGE: the message id to send the sender


class CommandHandler:
    def __init__(self, safety: SafetyMachine, source_system: int, source_component: int,
                 streams: GcsStreams | None = None):
        self.safety = safety
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        self.streams = streams
        self.ignored = {k: 0 for k in IGNORED}
        self.handled = 0

    def addressed_to_us(self, m) -> bool:
        return m.target_system == self.source_system and m.target_component == self.source_component

    def handle(self, m, now: float, link_name: str, peer=None) -> CommandOutcome | None:
        """One COMMAND_LONG received on `link_name` from `peer` at safety time `now`; None: not for us
        (no ACK)."""
        if not self.addressed_to_us(m):
            self.ignored["broadcast" if m.target_system == 0 or m.target_component == 0 else "other_target"] += 1
            return None
        self.handled += 1
        ev: list[Event] = []
        request = None
        if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1.0:
                ok, ev = self.safety.arm(now, force=(m.param2 == FORCE_MAGIC))
            elif m.param1 == 0.0:
                ok, ev = self.safety.disarm()
            else:
                ok = False
            result = M.MAV_RESULT_ACCEPTED if ok else (
                M.MAV_RESULT_TEMPORARILY_REJECTED if m.param1 == 1.0 else M.MAV_RESULT_DENIED)
            event(log, "command", link=link_name, command="ARM_DISARM", param1=m.param1,
                  source=f"{m.get_srcSystem()}/{m.get_srcComponent()}", result=int(result))
        elif m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL and self.streams is not None:
            result = self.streams.set_interval(peer, int(m.param1), float(m.param2))
        elif m.command == M.MAV_CMD_REQUEST_MESSAGE and self.streams is not None:
            mid = int(m.param1) if m.param1 == m.param1 else -1
            if mid in REQUESTABLE_IDS:
                result, request = M.MAV_RESULT_ACCEPTED, mid
            else:
                result = M.MAV_RESULT_DENIED
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        ack = M.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        return CommandOutcome(ack, ev, request)

    def counters(self) -> dict:
        return {"handled": self.handled, **{f"ignored_{k}": v for k, v in self.ignored.items()}}
