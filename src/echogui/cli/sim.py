"""echogui sim [--phantom NAME] [--lidar-link PATH] [--robot-host 127.0.0.1] [--seed N]

The simulated world: a UR5e controller on the robot host's ports 30004/29999/30003 and an
RPLIDAR C1 on a pseudo-terminal symlinked at PATH, sharing one kinematic state; prints a
JSON ready line and runs until interrupted. See echogui.devices.sim.world.
"""

from __future__ import annotations

HELP = "run the simulated world (UR5e controller + RPLIDAR C1 on a pty) until interrupted"


def add_arguments(p):
    from echogui.devices.sim.options import add_arguments as sim_arguments

    sim_arguments(p)


def run(args) -> int:
    from echogui.devices.sim.world import run as world_run

    return world_run(args)
