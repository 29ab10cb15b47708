"""`echogui exam`: bad input is one line and exit status 2, before any device starts (the
whole examination is run by tests/gui/test_exam_session.py)."""

import pytest

from echogui.cli import main


@pytest.mark.parametrize("args, words", [
    (["--clearance-m", "5"], "--clearance-m must be within"),
    (["--phantom", "nobody"], "no phantom named 'nobody'"),
    (["--head-axis", "+z", "--anterior-axis", "+z"], "axis"),
    (["--calibration", "missing.json"], "missing.json"),
])
def test_bad_options_are_one_line_and_status_2(args, words, tmp_path, capsys):
    out = tmp_path / "session"
    assert main(["exam", "-o", str(out), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not out.exists()  # nothing was started or written


def test_an_existing_examination_is_never_written_into(tmp_path, capsys):
    out = tmp_path / "session"
    out.mkdir()
    (out / "session.json").write_text("{}")
    assert main(["exam", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty" in err[0], err
    assert (out / "session.json").read_text() == "{}"
