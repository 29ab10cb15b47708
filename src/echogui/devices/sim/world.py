"""The live simulated world (`echogui sim`, `python -m echogui.devices.sim`).

One process holds one kinematic state: a `SimulatedURController` on the robot host's ports
(30004/29999/30003) and a `C1Emulator` on a pseudo-terminal symlinked at the LiDAR link
path. The emulator asks `World.sample_source(t_emit)` for the samples it emits; each is
ray-cast from the LiDAR's true pose at that instant,
T_B_L(t) = controller.tcp_poses_at(t) @ TRUE_T_C_L, against the work cell: bed, a phantom
lying at the bed marks, and the calibration board on its side table where the layout
(`core.planning.DEFAULT_LAYOUT`) says it is, so the app's calibration plan (which uses the
same layout) finds it.

On start the process prints one JSON line on stdout, e.g.
    {"ready": true, "lidar_port": "<tmp>/echogui-sim-123/lidar", "robot_host": "127.0.0.1",
     "board_T_B": [[...]], "layout": {...}, "phantom": "male_stocky", "seed": 0, "pid": 123}
and runs until SIGINT/SIGTERM (or, with --exit-on-stdin-eof, until its parent closes
stdin). Lines on stdin inject faults and answer one line each ("ok", "error ...", or JSON):
`pstop`, `estop`, `drop [close|silent]`, `clear [full]`, `status` go to the controller;
`lidar METHOD [ARG...]` calls the emulator's fault-injection method of that name.
A start-up failure (port in use, bad phantom, link path taken) prints one line on stderr
and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from echogui.core import planning
from echogui.core.errors import InputError
from echogui.core.io import to_jsonable
from echogui.devices.sim import mount
from echogui.devices.sim.scene import available_phantoms, build_scene, default_phantom_name, patient_placement
from echogui.devices.sim.sensor import C1Model, C1Sensor


@dataclass
class WorldConfig:
    phantom: str | None = None          # None: the default subject; "none": empty bed
    seed: int = 0
    lidar_link: str | None = None       # None: a fresh temporary path
    robot_host: str = "127.0.0.1"
    layout: planning.WorkcellLayout = field(default_factory=lambda: planning.DEFAULT_LAYOUT)
    model: C1Model = field(default_factory=C1Model)
    T_C_L_true: np.ndarray = field(default_factory=lambda: mount.TRUE_T_C_L.copy())
    patient_shift_m: tuple = (0.0, 0.0)
    patient_yaw_deg: float = 0.0
    patient: object = None              # a devices.sim.patient.PatientSpec: a widened patient
                                        # (then `phantom` and the shift/yaw above are ignored)


class World:
    def __init__(self, config: WorldConfig):
        self.config = config
        self.patient = None
        if config.patient is not None:
            from echogui.devices.sim.patient import realize

            try:
                self.patient = realize(config.patient, config.layout)
            except ValueError as exc:   # a spec whose ground truth would be doubtful
                raise InputError(f"the patient spec cannot be realised: {exc}") from None
            self.phantom = self.patient.body.name
            self.T_B_P = self.patient.T_B_P
            self.scene = build_scene((self.patient.vertices, self.patient.faces), with_bed=True, with_board=True,
                                     board_T_B=config.layout.board_T_B, patient_T_B=self.T_B_P,
                                     layout=config.layout, bed=self.patient.mattress,
                                     extra_meshes=self.patient.scene_meshes(config.layout))
            self.scene.motion = self.patient.motion(self.scene.index("body"))
        else:
            names = available_phantoms()
            name = default_phantom_name() if config.phantom is None else config.phantom
            if name != "none" and name not in names:
                raise InputError(f"no phantom named {name!r} (known: {', '.join(names)}, none)")
            self.phantom = None if name == "none" else name
            self.T_B_P = patient_placement(config.layout, config.patient_shift_m, config.patient_yaw_deg)
            self.scene = build_scene(self.phantom, with_bed=True, with_board=True,
                                     board_T_B=config.layout.board_T_B, patient_T_B=self.T_B_P,
                                     layout=config.layout)
        self.sensor = C1Sensor(self.scene, config.model, seed=config.seed)
        self._lock = threading.Lock()  # the emulator may call from more than one thread
        self._tmpdir = None
        self.lidar_link = config.lidar_link
        self.controller = None
        self.emulator = None

    # ------------------------------------------------------------------ kinematics -> samples
    def sample_source(self, t_emit: np.ndarray):
        """(angle_deg, range_m, quality, start_flag) for emission times on the host's
        monotonic clock (the clock the controller's pose history uses)."""
        t = np.asarray(t_emit, dtype=float).reshape(-1)
        with self._lock:
            angle, start = self.sensor.angles_at(t)
            if t.size == 0:
                return angle, np.zeros(0), np.zeros(0, np.uint8), start
            T_B_C = self._tcp_poses(t)
            r, q = self.sensor.measure(T_B_C @ self.config.T_C_L_true, angle, t)
        return angle, r, q, start

    def _tcp_poses(self, t: np.ndarray) -> np.ndarray:
        c = self.controller
        if hasattr(c, "tcp_poses_at"):
            T, _valid = c.tcp_poses_at(t)  # clamped to the recorded span: the latest pose
            return np.asarray(T, dtype=float)
        return np.stack([c.tcp_pose_at(float(x)) for x in t])

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> dict:
        from echogui.devices.sim.c1_emulator import C1Emulator
        from echogui.devices.sim.ur_controller import SimulatedURController

        if self.lidar_link is None:
            self._tmpdir = tempfile.mkdtemp(prefix="echogui-sim-")
            self.lidar_link = os.path.join(self._tmpdir, "lidar")
        link = Path(self.lidar_link)
        if link.exists() and not link.is_symlink():
            raise InputError("LiDAR link path exists and is not a symlink", link)
        if not link.parent.is_dir():
            raise InputError("folder of the LiDAR link path does not exist", link.parent)
        self.controller = SimulatedURController(self.config.robot_host, tcp_offset_m=float(mount.T_F_C[2, 3]))
        try:
            self.controller.start()
        except OSError as exc:
            self.controller = None
            raise InputError(f"cannot bind the robot ports on {self.config.robot_host}: {exc}") from None
        self.emulator = C1Emulator(str(link), self.sample_source)
        start = getattr(self.emulator, "start", None)
        if callable(start):
            start()
        return self.ready_info()

    def ready_info(self) -> dict:
        return {
            "ready": True, "lidar_port": str(self.lidar_link), "robot_host": self.config.robot_host,
            "board_T_B": self.config.layout.board_T_B, "layout": self.config.layout.to_json(),
            "phantom": self.phantom, "seed": self.config.seed, "patient_T_B": self.T_B_P,
            "T_C_L_nominal": planning.NOMINAL_T_C_L, "pid": os.getpid(),
            **({} if self.patient is None else {
                "patient_spec": self.patient.spec.to_json(), "posture_family": self.patient.spec.posture.family,
                "pmi_B": self.patient.pmi_B, "pmi_normal_B": self.T_B_P[:3, :3] @ self.patient.pmi_normal}),
        }

    def stop(self) -> None:
        for obj in (self.emulator, self.controller):
            if obj is None:
                continue
            for name in ("close", "stop"):
                fn = getattr(obj, name, None)
                if callable(fn):
                    try:
                        fn()
                    except Exception as exc:  # keep stopping the rest; say what failed
                        print(f"echogui sim: while stopping: {exc}", file=sys.stderr)
                    break
        self.emulator = self.controller = None
        if self._tmpdir is not None:
            try:
                if os.path.islink(self.lidar_link):
                    os.unlink(self.lidar_link)
                os.rmdir(self._tmpdir)
            except OSError:
                pass
            self._tmpdir = None

    # ------------------------------------------------------------------ fault injection
    def command(self, line: str) -> str:
        parts = line.split()
        if not parts:
            return "error empty command"
        cmd, args = parts[0], parts[1:]
        c = self.controller
        try:
            if cmd == "pstop":
                c.trigger_protective_stop()
            elif cmd == "estop":
                c.trigger_emergency_stop()
            elif cmd == "drop":
                c.drop_connections(args[0] if args else "close")
            elif cmd == "clear":
                c.clear_faults(full=bool(args and args[0] == "full"))
            elif cmd == "status":
                st = {"robot": c.status()}
                stats = getattr(self.emulator, "stats", None)
                if stats is not None:
                    st["lidar"] = dict(vars(stats), scanning=bool(getattr(self.emulator, "scanning", False)))
                return json.dumps(to_jsonable(st))
            elif cmd == "lidar" and args:
                fn = getattr(self.emulator, args[0], None)
                if not callable(fn) or args[0].startswith("_"):
                    return f"error the LiDAR emulator has no command {args[0]!r}"
                out = fn(*[_parse_arg(a) for a in args[1:]])
                if out is not None:
                    return json.dumps(to_jsonable(out))
            else:
                return f"error unknown command {line.strip()!r}"
        except Exception as exc:  # report, keep serving
            return f"error {exc}"
        return "ok"


def _parse_arg(a: str):
    for conv in (int, float):
        try:
            return conv(a)
        except ValueError:
            pass
    return a


# ---------------------------------------------------------------------- command line


def run(args) -> int:
    """Start, print the ready line, serve until a signal; raises InputError on bad options."""
    if not args.robot_host.startswith("127."):
        raise InputError(f"--robot-host must be a loopback address (127.x.y.z), got {args.robot_host!r}")
    from echogui.devices.sim.patient_options import patient_from_args

    phantom = args.phantom
    patient, _, _ = patient_from_args(args, phantom, sweeps=False)
    shift = (0.0, 0.0) if args.patient_shift_m is None else tuple(args.patient_shift_m)
    world = World(WorldConfig(phantom=phantom, seed=args.seed, lidar_link=args.lidar_link,
                              robot_host=args.robot_host, patient_shift_m=shift,
                              patient_yaw_deg=0.0 if args.patient_yaw_deg is None else args.patient_yaw_deg,
                              patient=patient))
    done = threading.Event()
    previous = {}

    def on_signal(signum, frame):
        done.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, on_signal)
    out_lock = threading.Lock()
    try:
        info = world.start()
        with out_lock:
            print(json.dumps(to_jsonable(info)), flush=True)

        # "quit" always stops; EOF stops only when asked, because a start without a
        # terminal has stdin at EOF from the beginning and must keep running.
        _last_was_quit = [False]

        def reader():
            for line in sys.stdin:
                s = line.strip()
                if not s:
                    continue
                if s == "quit":
                    _last_was_quit[0] = True
                    break
                reply = world.command(s)
                with out_lock:
                    print(reply, flush=True)
            if args.exit_on_stdin_eof or _last_was_quit[0]:
                done.set()

        threading.Thread(target=reader, name="sim-stdin", daemon=True).start()
        while not done.wait(0.2):
            pass
    finally:
        world.stop()
        for sig, h in previous.items():
            signal.signal(sig, h)
    return 0


def main(argv=None) -> int:
    from echogui.devices.sim.options import add_arguments

    ap = argparse.ArgumentParser(prog="python -m echogui.devices.sim",
                                 description="The simulated world: UR5e controller + RPLIDAR C1 + ray-cast scene")
    add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        return run(args)
    except InputError as exc:
        print(f"echogui sim: error: {exc}", file=sys.stderr)
        return 2
