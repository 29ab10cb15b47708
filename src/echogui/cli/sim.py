"""echogui sim [--phantom NAME] [--lidar-link PATH] [--robot-host 127.0.0.1] [--seed N]

The simulated world: a UR5e controller on the robot host's ports 30004/29999/30003 and an
RPLIDAR C1 on a pseudo-terminal symlinked at PATH, sharing one kinematic state; prints a
JSON ready line and runs until interrupted. See echogui.devices.sim.world.
"""

from __future__ import annotations

from echogui.cli._patient import add_patient_arguments

HELP = "run the simulated world (UR5e controller + RPLIDAR C1 on a pty) until interrupted"


def add_arguments(p):
    # Defined here rather than in world.py so that `echogui --help` need not import numpy.
    p.add_argument("--phantom", default=None,
                   help="shipped phantom name, 'standin' or 'none'; default: the default subject")
    p.add_argument("--lidar-link", default=None, metavar="PATH",
                   help="symlink to create for the C1's pseudo-terminal (default: a temporary path)")
    p.add_argument("--robot-host", default="127.0.0.1", help="loopback address for the UR ports")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--patient-shift-m", type=float, nargs=2, default=None, metavar=("DX", "DY"),
                   help="patient lying off the bed marks, metres in {B} (default 0 0)")
    p.add_argument("--patient-yaw-deg", type=float, default=None, help="default 0")
    p.add_argument("--exit-on-stdin-eof", action="store_true",
                   help="stop when stdin closes (a parent process that dies closes it)")
    add_patient_arguments(p, sweeps=False)


def run(args) -> int:
    from echogui.devices.sim.world import run as world_run

    return world_run(args)
