"""The Sweeps page plans over the chest a previous examination found, or over the envelope."""

from __future__ import annotations

from echogui.core import planning
from gui_helpers import make_session, pose_dict


def test_a_previous_examination_sets_the_chest_and_a_session_without_one_is_refused(window, qtbot, tmp_path):
    page = window.pages["sweeps"]
    good = make_session(tmp_path, with_pose=False)
    good.save_pose({**pose_dict(), "method": "ours", "T_B_template": planning.DEFAULT_LAYOUT.T_B_bed.tolist(),
                    "registration_info": {"best_atlas": "male_thin"}})
    errors = []
    window.controller.error.connect(lambda title, text: errors.append((title, text)))
    assert page.use_previous(str(good.path))
    assert page.previous is not None and page.previous.region.length_m < planning.chest_region().length_m
    assert "male_thin" in page.chest_label.text() and page.forget_button.isEnabled()
    bad = make_session(tmp_path)  # its pose names no atlas
    assert not page.use_previous(str(bad.path))
    assert errors and "atlas" in errors[-1][1]
    assert page.previous is not None  # the good one stays
    assert page.use_previous(None)
    assert page.previous is None and "envelope" in page.chest_label.text()
    assert not page.forget_button.isEnabled()
