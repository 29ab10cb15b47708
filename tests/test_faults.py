"""The fault campaign's smaller form (benchmarks/faults.py has the counts): every part runs
with a few cases and its targets must hold, except the C1 wrong-sample rate, which needs the
benchmark's counts to be judged (here a handful of wrong samples in 4,000 decide it;
tests/devices/lidar cover the decoders and the plausibility check)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from fault_campaign import c1, live, motions, sessions  # noqa: E402

pytestmark = [pytest.mark.timeout(240)]


def _holds(targets: dict, skip=()) -> list[str]:
    return [f"{k}: {v} > {lim}" for k, (v, lim) in targets.items() if k not in skip and v > lim]


def test_c1_decoders_take_corrupt_streams_without_exceptions_hangs_or_growth():
    res = c1.run(scale=0.02, seed=1)
    assert not _holds(res["targets"], skip=("C1 wrong samples at 0.1 % corruption (worst %)",)), res["targets"]
    assert sum(r["emitted"] for r in res["rows"]) > 10_000  # it decoded something


def test_the_gate_approves_nothing_outside_the_envelope():
    res = motions.run(300, seed=1)
    assert not _holds(res["targets"]), res["examples"]
    assert res["counts"]["approved"] > 20 and res["counts"]["refused"] > 100


def test_mutated_sessions_are_refused_cleanly_and_nothing_is_written_outside(monkeypatch):
    monkeypatch.setenv("QT_QPA_PLATFORM", "offscreen")
    res = sessions.run(8, seed=1, script=REPO / "benchmarks" / "faults.py")
    assert not _holds(res["targets"]), res["examples"]
    assert res["table"]["open"]["refused"] > 0


@pytest.mark.slow
@pytest.mark.xdist_group("live_world")
def test_live_faults_halt_the_arm_keep_the_data_and_say_one_clear_thing():
    host = f"127.{60 + int(os.environ.get('PYTEST_XDIST_WORKER', 'gw0')[2:] or 0)}.{os.getpid() % 250}.7"
    res = live.run(1, seed=2, host=host, durations={"calibration": 3.0, "sweeps": 4.0, "move to pose": 2.0})
    assert not _holds(res["targets"]), res["examples"]
    assert sum(t["trials"] for t in res["table"].values()) == 4
