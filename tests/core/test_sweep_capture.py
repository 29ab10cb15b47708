"""One SweepCapture type: the contract's keys, written and read as the contract file, mapped
by the reconstruction whichever way it came."""

import dataclasses

import numpy as np

from echogui.core import io
from echogui.core.reconstruction import reconstruct
from echogui.core.session import Session
from echogui.core.sweep_capture import KEYS, SweepCapture
from test_reconstruction import T_C_L, sweep_capture


def test_its_fields_are_the_contracts_keys():
    assert KEYS == tuple(f.key for f in io.SWEEP_CAPTURE)
    assert [f.name for f in dataclasses.fields(SweepCapture)] == list(KEYS)


def test_it_is_saved_as_the_contract_file_and_loaded_back(tmp_path):
    cap = SweepCapture.from_arrays(sweep_capture())
    assert cap.quality.dtype == np.uint8 and cap.sweep_index.dtype == np.int8 and cap.n_samples == len(cap.lidar_t)
    s = Session.create(tmp_path)
    s.save_sweep_capture(cap, complete=True)
    raw = io.load_sweep_capture(s.file("sweeps"))  # the contract loader, with all its checks
    assert set(raw) == set(KEYS)
    back = s.load_sweeps()
    assert isinstance(back, SweepCapture)
    for k in KEYS:
        np.testing.assert_array_equal(back[k], cap[k])
    assert dict(back).keys() == dict(cap).keys()


def test_the_reconstruction_reads_it_or_a_mapping_of_its_keys():
    arrays = sweep_capture()
    a = reconstruct(SweepCapture.from_arrays(arrays), T_C_L)
    b = reconstruct(arrays, T_C_L)
    assert len(a) > 0 and np.allclose(a.points, b.points)
