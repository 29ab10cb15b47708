"""The simulated controller's RTDE server (port 30004): recipes, the 500 Hz output stream
and input registers written by the clients.

Each client connection has its own output recipe (names, struct, rate divider) and input
recipes (ids 1, 2, 3... in the order set up, as ur_rtde assumes). The values streamed are
the controller's state of the tick (`state_values`) over a table of static defaults.
"""

from __future__ import annotations

import socket
import struct
import threading

from echogui.devices.sim import rtde_wire as W

CONTROLLER_VERSION = (5, 15, 0, 0)


class RTDEConnection:
    def __init__(self, sock: socket.socket, addr):
        self.sock = sock
        self.addr = addr
        self.send_lock = threading.Lock()
        self.out_names: list[str] = []
        self.out_struct: struct.Struct | None = None
        self.out_vec: list[bool] = []
        self.out_every = 1
        self.out_recipe_id = 0
        self.inputs: dict[int, tuple[list[str], struct.Struct]] = {}
        self.next_input_id = 1
        self.started = False
        self.closed = False

    def send(self, data: bytes) -> bool:
        with self.send_lock:
            if self.closed:
                return False
            try:
                self.sock.sendall(data)
                return True
            except OSError:
                self.close()
                return False

    def close(self):
        self.closed = True
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self.sock.close()
        except OSError:
            pass


def static_values() -> dict:
    vals = {}
    for name, typ in W.OUTPUT_TYPES.items():
        n = W.TYPE_SIZES[typ]
        zero = 0 if typ in ("UINT64", "UINT32", "INT32", "VECTOR6INT32", "UINT8") else 0.0
        vals[name] = tuple([zero] * n) if n > 1 else zero
    vals.update(joint_mode=(253,) * 6, speed_scaling=1.0, target_speed_fraction=1.0,
                actual_main_voltage=48.0, actual_robot_voltage=48.0, actual_joint_voltage=(48.0,) * 6,
                joint_temperatures=(30.0,) * 6, actual_tool_accelerometer=(0.0, 0.0, 9.81),
                payload=0.35, payload_cog=(0.0, 0.0, 0.05), actual_execution_time=0.3)
    return vals


def state_values(ctrl, t) -> dict:
    """The dynamic outputs of one tick (call under the controller's lock)."""
    arm, script = ctrl.arm, ctrl.script
    q = tuple(arm.q.tolist())
    qd = tuple(arm.qd.tolist())
    pose = tuple(arm.pose.tolist())
    speed = tuple(arm.tcp_speed.tolist())
    v = {
        "timestamp": t, "actual_q": q, "target_q": q, "actual_qd": qd, "target_qd": qd,
        "actual_TCP_pose": pose, "target_TCP_pose": pose, "actual_TCP_speed": speed,
        "target_TCP_speed": speed, "robot_mode": ctrl.robot_mode, "safety_mode": ctrl.safety_mode,
        "runtime_state": script.runtime_state, "robot_status_bits": ctrl.robot_status_bits(),
        "safety_status_bits": ctrl.safety_status_bits(), "speed_scaling": arm.speed_scaling,
        "joint_mode": (255 if ctrl.robot_mode == ctrl.ROBOT_MODE_RUNNING else 253,) * 6,
    }
    for i in range(3):
        v[f"output_int_register_{i}"] = script.out_int[i]
    for i in range(6):
        v[f"output_double_register_{i}"] = script.out_double[i]
    return v


class RTDEServer:
    """The RTDE clients of one controller; `serve` runs one client's thread, `stream` sends
    one tick's package to every started client whose rate divider is due."""

    def __init__(self, ctrl):
        self.ctrl = ctrl
        self.conns: list[RTDEConnection] = []
        self._static = static_values()

    def close_all(self):
        for c in list(self.conns):
            c.close()
        self.conns.clear()

    def serve(self, sock, addr):
        c = RTDEConnection(sock, addr)
        self.conns.append(c)
        reader = W.MessageReader()
        sock.settimeout(0.5)
        try:
            while self.ctrl.running and not c.closed:
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    continue
                if not data:
                    break
                for mtype, payload in reader.feed(data):
                    self._handle(c, mtype, payload)
        except (OSError, ValueError, struct.error, IndexError):
            pass  # a malformed client: drop it, keep serving the others
        finally:
            c.close()

    def _handle(self, c: RTDEConnection, mtype: int, payload: bytes):
        if mtype == W.REQUEST_PROTOCOL_VERSION:
            c.send(W.pack(mtype, b"\x01"))
        elif mtype == W.GET_URCONTROL_VERSION:
            c.send(W.pack(mtype, struct.pack(">IIII", *CONTROLLER_VERSION)))
        elif mtype == W.CONTROL_PACKAGE_SETUP_OUTPUTS:
            freq = struct.unpack(">d", payload[:8])[0] if len(payload) >= 8 else 500.0
            names = W.split_names(payload[8:])
            types = [W.OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            if "NOT_FOUND" not in types and names:
                c.out_recipe_id = 1
                c.out_names = names
                c.out_vec = [W.TYPE_SIZES[t] > 1 for t in types]
                c.out_struct = W.recipe_struct(types)
                rate = freq if freq == freq and freq >= 1.0 else 1.0  # NaN or < 1 Hz: 1 Hz
                c.out_every = max(1, int(round((1.0 / self.ctrl.dt) / min(rate, 1e6))))
                rid = 1
            else:
                rid = 0
            c.send(W.pack(mtype, bytes([rid]) + ",".join(types).encode()))
        elif mtype == W.CONTROL_PACKAGE_SETUP_INPUTS:
            names = W.split_names(payload)
            types = [W.input_type(n) for n in names]
            rid = c.next_input_id
            c.next_input_id += 1
            if "NOT_FOUND" not in types:
                c.inputs[rid] = (names, W.recipe_struct(types))
            c.send(W.pack(mtype, bytes([rid % 256]) + ",".join(types).encode()))
        elif mtype == W.CONTROL_PACKAGE_START:
            with c.send_lock:
                try:
                    c.sock.sendall(W.pack(mtype, b"\x01"))
                except OSError:
                    c.closed = True
                c.started = c.out_struct is not None
        elif mtype == W.CONTROL_PACKAGE_PAUSE:
            with c.send_lock:
                c.started = False
                try:
                    c.sock.sendall(W.pack(mtype, b"\x01"))
                except OSError:
                    c.closed = True
        elif mtype == W.DATA_PACKAGE and payload:
            recipe = c.inputs.get(payload[0])
            if recipe is None:
                return
            names, st = recipe
            try:
                vals = st.unpack(payload[:st.size])[1:]
            except struct.error:
                return
            self.ctrl.apply_inputs(names, vals)

    def stream(self, tick: int, dyn: dict):
        for c in list(self.conns):
            if c.closed:
                try:
                    self.conns.remove(c)
                except ValueError:
                    pass
                continue
            if not c.started or c.out_struct is None or tick % c.out_every:
                continue
            flat = [c.out_recipe_id]
            for name, is_vec in zip(c.out_names, c.out_vec):
                val = dyn.get(name)
                if val is None:
                    val = self._static[name]
                if is_vec:
                    flat.extend(val)
                else:
                    flat.append(val)
            try:
                data = c.out_struct.pack(*flat)
            except struct.error:
                continue
            c.send(W.pack(W.DATA_PACKAGE, data))
