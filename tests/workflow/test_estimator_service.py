"""The warm estimator process: an estimate through it, and a scan prepared ahead (its
preprocessing done before the operator asks) giving the same pose for less of the wait."""

from __future__ import annotations

import numpy as np
import pytest

from echogui.core.reconstruction import reconstruct
from echogui.devices.sim.capture import SimOptions, simulate_sweeps
from echogui.workflow.estimator_service import EstimatorService

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def service():
    s = EstimatorService().start()
    assert s.wait_ready(180.0)
    yield s
    s.close()


def _scan(seed: int) -> np.ndarray:
    sweeps, truth = simulate_sweeps(SimOptions(seed=seed))
    return np.asarray(reconstruct(sweeps, np.asarray(truth["T_C_L"])).points)


def test_a_prepared_scan_gives_the_same_pose_from_its_preprocessing(service):
    pts = _scan(1)
    choices = {"template": "auto"}
    cold = service.estimate(pts, choices)
    assert "preprocess_ahead_s" not in cold.timings and cold.timings["preprocess_s"] > 0.05
    assert service.prepare(pts, choices)
    warm = service.estimate(pts, choices)
    assert warm.timings["preprocess_ahead_s"] > 0.05  # it started from the preprocessing done ahead
    np.testing.assert_allclose(warm.pose["probe_point_m"], cold.pose["probe_point_m"], atol=1e-9)
    np.testing.assert_allclose(warm.pose["probe_normal"], cold.pose["probe_normal"], atol=1e-9)
    assert warm.pose["converged"] == cold.pose["converged"]
    assert len(warm.preprocess.points) == len(cold.preprocess.points)


def test_a_prepared_scan_is_used_only_for_the_same_points_and_choices(service):
    a, b = _scan(2), _scan(3)
    assert service.prepare(a, {"template": "auto"})
    assert "preprocess_ahead_s" not in service.estimate(b, {"template": "auto"}).timings  # other points
    assert service.prepare(a, {"template": "auto", "anterior_axis": "+z"})
    r = service.estimate(a, {"template": "auto", "head_axis": "-y"})  # other axes: preprocessed again
    assert "preprocess_ahead_s" not in r.timings
    # a prepare that fails (no such axis) costs nothing: the estimate says what is wrong
    assert service.prepare(a, {"template": "auto", "head_axis": "+q"})
    from echogui.workflow.child_process import ChildFailed

    with pytest.raises(ChildFailed, match="axis"):
        service.estimate(a, {"template": "auto", "head_axis": "+q"})
    assert "preprocess_ahead_s" not in service.estimate(b, {"template": "auto"}).timings
