"""The declared device interfaces: the real drivers implement every member with the declared
signature, and nothing else in src/ implements them (the simulator sits behind the wire
protocols, not behind these interfaces)."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

from echogui.devices.interfaces import Lidar, Robot
from echogui.devices.lidar.c1 import RPLidarC1
from echogui.devices.robot.serialized import SerializedRobot
from echogui.devices.robot.ur import URRobot

SRC = Path(__file__).resolve().parents[2] / "src" / "echogui"
# interface -> the classes in src/ allowed behind it (SerializedRobot: a lock around URRobot)
IMPLEMENTATIONS = {Lidar: {"RPLidarC1"}, Robot: {"URRobot", "SerializedRobot"}}


def members(proto) -> dict[str, object]:
    """Methods and properties the protocol declares (data attributes are in `__annotations__`)."""
    return {n: v for n, v in vars(proto).items() if not n.startswith("_") and (callable(v) or isinstance(v, property))}


def _params(fn) -> list[tuple[str, object, object]]:
    sig = inspect.signature(fn)
    return [(p.name, p.kind, p.default) for p in sig.parameters.values() if p.name != "self"]


@pytest.mark.parametrize("proto, cls", [(Lidar, RPLidarC1), (Robot, URRobot), (Robot, SerializedRobot)])
def test_driver_implements_the_whole_interface(proto, cls):
    missing, different = [], []
    for name, declared in members(proto).items():
        actual = inspect.getattr_static(cls, name, None)
        if actual is None:
            missing.append(name)
        elif isinstance(declared, property):
            if not isinstance(actual, property):
                different.append(f"{name}: declared a property, is {type(actual).__name__}")
        elif _params(declared) != _params(actual):
            different.append(f"{name}{inspect.signature(actual)} != declared {name}{inspect.signature(declared)}")
    assert not missing and not different, {"missing": missing, "different": different}


def test_robot_data_attributes_are_set_by_the_driver():
    r = URRobot("127.0.0.1")
    for name in Robot.__annotations__:
        assert hasattr(r, name), name
    s = SerializedRobot(r)
    assert s.host == r.host and s.history is r.history


def _classes_with(method_names: set[str]) -> set[str]:
    """Classes in src/ that define every one of these methods (structurally, by their source,
    counting what they inherit from classes in src/, e.g. URRobot from ur_state.URStateReader)."""
    defined: dict[str, set[str]] = {}
    bases: dict[str, list[str]] = {}
    for path in SRC.rglob("*.py"):
        if path.name == "interfaces.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                defined[node.name] = {n.name for n in node.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
                bases[node.name] = [b.id for b in node.bases if isinstance(b, ast.Name)]

    def methods(name: str, seen: frozenset = frozenset()) -> set[str]:
        up = [methods(b, seen | {name}) for b in bases.get(name, ()) if b not in seen | {name}]
        return defined.get(name, set()).union(*up)

    return {name for name in defined if method_names <= methods(name)}


@pytest.mark.parametrize("proto", [Lidar, Robot])
def test_only_the_real_drivers_are_behind_the_interfaces(proto):
    methods = {n for n, v in members(proto).items() if not isinstance(v, property)}
    assert _classes_with(methods) == IMPLEMENTATIONS[proto]
