"""COMMAND_LONG handling of rtd: what to answer (COMMAND_ACK) and which safety events to announce.

Addressing: a command is for us when target_system is 0 or links.source_system and target_component is 0
or links.source_component; others are ignored (no ACK). MAV_CMD_COMPONENT_ARM_DISARM: param1 1 arm (param2
21196 forces it), 0 disarm, anything else DENIED; an arm that the safety machine refuses is
TEMPORARILY_REJECTED. MAV_CMD_NAV_LOITER_UNLIM (hold) and MAV_CMD_MISSION_START never reach this handler: the
loop gives them to daemon.mission first. Every other command is UNSUPPORTED. No I/O: the loop sends and announces.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

from daemon.safety import Event, SafetyMachine
from runtime.events import event
from wire.mavlink import M

log = logging.getLogger("rtd")
FORCE_MAGIC = 21196.0


@dataclass
class CommandOutcome:
    ack: object                                  # the COMMAND_ACK to send back on the link it came from
    events: list[Event] = field(default_factory=list)   # safety events to apply and announce


class CommandHandler:
    def __init__(self, safety: SafetyMachine, source_system: int, source_component: int):
        self.safety = safety
        self.source_system = int(source_system)
        self.source_component = int(source_component)

    def addressed_to_us(self, m) -> bool:
        return m.target_system in (0, self.source_system) and m.target_component in (0, self.source_component)

    def handle(self, m, now: float, link_name: str) -> CommandOutcome | None:
        """One COMMAND_LONG received on `link_name` at safety time `now`; None when not for us."""
        if not self.addressed_to_us(m):
            return None
        ev: list[Event] = []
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
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        ack = M.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        return CommandOutcome(ack, ev)
