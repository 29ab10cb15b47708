"""The simulated world's command-line options, shared by `echogui sim` and
`python -m echogui.devices.sim`. Import-light on purpose (no numpy, no Open3D): `echogui
--help` builds every sub-command's parser."""

from __future__ import annotations

import argparse

from echogui.devices.sim.patient_options import add_patient_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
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
