"""Thruster allocation shared by the daemon (wrench -> commands) and the SITL (commands -> forces)."""
from .effectiveness import effectiveness
from .solver import Allocator, AllocationResult, DEFAULT_PRIORITY, DOF_NAMES
from .thrust_map import command_to_thrust, curve_limits, pwm_to_thrust, thrust_to_command, thrust_to_pwm

__all__ = ["effectiveness", "Allocator", "AllocationResult", "DEFAULT_PRIORITY", "DOF_NAMES",
           "command_to_thrust", "thrust_to_command", "pwm_to_thrust", "thrust_to_pwm", "curve_limits",
           "allocator_for"]


def allocator_for(thrusters, priority=DEFAULT_PRIORITY, available=None) -> Allocator:
    """Allocator for a vehicle.params.ThrusterSet (duck-typed: positions, directions, lower, upper);
    available: per-thruster mask (None: all)."""
    B = effectiveness(thrusters.positions, thrusters.directions)
    return Allocator(B, thrusters.lower, thrusters.upper, priority=priority, available=available)
