"""ur_rtde's control script (`rtde_control.script`) as the simulated controller runs it.

The "program" is the script's main loop over RTDE registers: output_int_register_0 = 1
ready, 2 done; the client writes a command id to input_int_register_0 with its parameters
in input_double_register_0..; asynchronous moves report progress in output_int_register_2.
Commands: MOVEJ 1, MOVEJ_IK 2, MOVEL 3, MOVEL_FK 4, SPEED_STOP 15, SERVO_STOP 16, SET_TCP 29,
IK 30/46, PROTECTIVE_STOP 31, STOPL 33, STOPJ 34, 36/37, GET_TCP_OFFSET 40, FK 43/44,
IS_STEADY 47, IK-has-solution 60/61, SET_WATCHDOG 35, WATCHDOG 99 (a kick), STOP_SCRIPT 255.

The watchdog is the controller's `rtde_set_watchdog("input_int_register_0", f, "stop")`,
which ur_rtde's script calls on SET_WATCHDOG: when no client has written that register for
1/f s, the program stops (and with it the arm). All watchdogs go with the program.

A command with a non-finite or meaningless parameter (a NaN pose, a negative speed) is a
script runtime error, as URScript raises one: the program halts, the arm stops, the
controller keeps running and says why (`fault_reason`).
"""

from __future__ import annotations

import numpy as np

from echogui.core.geometry import T_to_pose_vector, pose_vector_to_T
from echogui.devices.robot import kinematics as kin
from echogui.devices.robot.trajectory import JointPath, LinearPath

RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
_REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71, 99}
WATCHED_REGISTER = "input_int_register_0"


class ScriptError(Exception):
    """A URScript runtime error: the program stops."""


def _finite(values, what: str) -> np.ndarray:
    a = np.array(values, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ScriptError(f"{what} is not finite")
    return a


def _positive(value: float, what: str) -> float:
    if not (np.isfinite(value) and value > 0):
        raise ScriptError(f"{what} must be positive, got {value}")
    return float(value)


class ScriptInterpreter:
    """The registers and the program state; `step(t)` is one `sync()` of the script.
    Calls the controller (`ctrl`) for motion and protective stops, under its lock."""

    def __init__(self, ctrl):
        self.ctrl = ctrl
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.runtime_state = RUNTIME_STOPPED
        self._executing = False
        self.blocked = None  # "move" | "stop" while a synchronous command is running
        self._async_move = False
        self._async_stop = False
        self._wr_count = 0
        self._op_id = 0
        self.commands_log: list[tuple[float, int]] = []  # (controller time, cmd) for tests
        self.watchdog_period_s: float | None = None
        self.last_input_s = 0.0  # host monotonic time of the watched register's last update

    # -- program state
    def start_program(self):
        c = self.ctrl
        if self.runtime_state == RUNTIME_PLAYING:
            return
        if not c.can_run_program():
            return  # the real controller refuses to start a program in this state
        self.runtime_state = RUNTIME_PLAYING
        self._executing = False
        self.blocked = None
        self._async_move = self._async_stop = False
        self._write_async(-1)  # reset_async_progress()
        self.out_int[0] = 1  # signal_ready()

    def end_program(self):
        self.runtime_state = RUNTIME_STOPPED
        self.blocked = None
        self._executing = False
        self.watchdog_period_s = None

    def input_updated(self, name: str, now_s: float) -> None:
        if name == WATCHED_REGISTER:
            self.last_input_s = now_s

    def watchdog_expired(self, now_s: float) -> float | None:
        """Seconds since the watched register's last update, if the watchdog has run out."""
        if self.watchdog_period_s is None or not self.playing:
            return None
        quiet = now_s - self.last_input_s
        return quiet if quiet > self.watchdog_period_s else None

    @property
    def playing(self) -> bool:
        return self.runtime_state == RUNTIME_PLAYING

    def reset_registers(self):
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48

    # -- async progress word and the hand-shake
    def _write_async(self, value: int):
        self._wr_count = 0 if self._wr_count >= 127 else self._wr_count + 1
        if value == 0:
            self._op_id = 0 if self._op_id >= 127 else self._op_id + 1
        reg = self._wr_count * 65536 + self._op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.out_int[2] = reg

    def _signal_done(self):
        self.out_int[0] = 2

    def kill_async_move(self):
        if self._async_move:
            self._async_move = False
            self._write_async(-1)

    def motion_finished(self):
        """The arm finished (or stopped) the current motion."""
        if self._async_move:
            self._async_move = False
            self._write_async(-1)
        if self._async_stop:
            self._async_stop = False
            self._write_async(-1)
        if self.blocked is not None:
            self.blocked = None
            self._signal_done()

    def start_motion(self, path, speed, acc, asynchronous, t):
        self.kill_async_move()
        self.ctrl.arm.start(path, speed, acc, t)
        if asynchronous:
            self._async_move = True
            self._write_async(0)
            self._signal_done()
        else:
            self.blocked = "move"

    # -- one sync() of the script
    def step(self, t):
        if self.runtime_state != RUNTIME_PLAYING or self.blocked is not None:
            return
        cmd = self.in_int[0]
        if cmd in _REALTIME_CMDS:
            self._run(cmd, t)
            self.out_int[0] = 1
        elif cmd == 0:
            self._executing = False
            self.out_int[0] = 1
        elif not self._executing:
            self._executing = True
            self._run(cmd, t)

    def _run(self, cmd: int, t: float):
        try:
            self._process(cmd, t)
        except ScriptError as exc:
            self.ctrl.script_error(f"script runtime error in command {cmd}: {exc}")

    def _process(self, cmd: int, t: float):
        if cmd == 99:  # a watchdog kick: the register's update is the whole point
            return
        self.commands_log.append((t, cmd))
        c = self.ctrl
        arm = c.arm
        d = self.in_double
        asynchronous = self.in_int[1] == 1
        done = True
        if cmd in (1, 2, 3, 4):
            target = _finite(d[0:6], "the target")
            speed, acc = _positive(d[6], "speed"), _positive(d[7], "acceleration")
            if cmd in (1, 2):
                q_target = target if cmd == 1 else kin.ik_closest(pose_vector_to_T(target), arm.q, arm.T_ft)
                if q_target is None or not kin.within_joint_limits(q_target):
                    c.protective_stop("moveJ target outside the joint limits or unreachable")
                    return
                self.start_motion(JointPath(arm.q, q_target), speed, acc, asynchronous, t)
            else:
                T_target = pose_vector_to_T(target) if cmd == 3 else kin.fk(target, arm.T_ft)
                self.start_motion(LinearPath(arm.T, T_target), speed, acc, asynchronous, t)
            done = False
        elif cmd in (33, 34):
            dec = max(d[0], 1e-3) if np.isfinite(d[0]) else 10.0
            stop_move = True
            if self._async_stop:
                stop_move = False
                self._async_stop = False
                self._write_async(-1)
            if stop_move:
                self.kill_async_move()
            if arm.motion is not None:
                if not arm.motion.stopping:
                    arm.stop(t, dec)
                if asynchronous:
                    self._async_stop = True
                    self._write_async(0)
                else:
                    self.blocked = "stop"
                    done = False
        elif cmd in (15, 16):
            if arm.motion is not None:
                self.kill_async_move()
                arm.stop(t, max(d[0], 1e-3) if np.isfinite(d[0]) else 10.0)
                self.blocked = "stop"
                done = False
        elif cmd == 29:
            T_ft = pose_vector_to_T(_finite(d[0:6], "the TCP offset"))
            if np.linalg.norm(T_ft[:3, 3]) > 1.0:
                raise ScriptError("the TCP offset is more than 1 m from the flange")
            arm.set_tcp(T_ft)
        elif cmd == 31:
            c.protective_stop("protective stop requested by the client")
            return
        elif cmd == 35:
            self.watchdog_period_s = 1.0 / _positive(d[0], "the watchdog frequency")
            self.last_input_s = c.now()
        elif cmd in (36, 37):
            self.out_int[1] = 1
        elif cmd == 40:
            self.out_double[0:6] = T_to_pose_vector(arm.T_ft).tolist()
        elif cmd == 43:
            self.out_double[0:6] = arm.pose.tolist()
        elif cmd == 44:
            T = kin.fk(_finite(d[0:6], "the joint vector"), pose_vector_to_T(_finite(d[6:12], "the TCP offset")))
            self.out_double[0:6] = T_to_pose_vector(T).tolist()
        elif cmd in (30, 46):
            near = _finite(d[6:12], "the seed joints") if cmd == 30 else arm.q
            q = kin.ik_closest(pose_vector_to_T(_finite(d[0:6], "the pose")), near, arm.T_ft)
            if q is None:
                c.protective_stop("get_inverse_kin: no solution")
                return
            self.out_double[0:6] = q.tolist()
        elif cmd == 47:
            self.out_int[1] = int(arm.motion is None)
        elif cmd in (60, 61):
            near = _finite(d[6:12], "the seed joints") if cmd == 61 else arm.q
            pose = pose_vector_to_T(_finite(d[0:6], "the pose"))
            self.out_int[1] = int(kin.ik_closest(pose, near, arm.T_ft) is not None)
        elif cmd == 255:
            c.stop_motion()
            self.kill_async_move()
            self.end_program()
            return
        if done:
            self._signal_done()
