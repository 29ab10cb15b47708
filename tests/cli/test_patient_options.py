"""`echogui simulate` / `echogui sim` widened-patient options: good ones write the spec into the
truth, bad ones exit 2 with one line and write nothing."""

import json

import pytest

from echogui.cli import main as cli_main


def test_a_population_patient_capture_records_its_spec(tmp_path, capsys):
    out = tmp_path / "s.npz"
    rc = cli_main(["simulate", "sweeps", "-o", str(out), "--phantom", "tune-07", "--left-arm", "bed:50:30:head",
                   "--right-arm", "abdomen:12:0.0:0.10", "--neck-flexion-deg", "15", "--breathing-mm", "6",
                   "--sink-m", "0.02", "--patient-shift-m", "0.03", "-0.05", "--sweep-aim", "patient",
                   "--speed-m-s", "0.2"])
    assert rc == 0, capsys.readouterr().err
    truth = json.loads((tmp_path / "s.truth.json").read_text())
    spec = truth["patient_spec"]
    assert spec["body"] == "tune-07" and spec["posture"]["left"]["abduction_deg"] == 50.0
    assert spec["posture"]["right"]["hand"] == "abdomen" and spec["breathing"]["amplitude_m"] == pytest.approx(0.006)
    assert spec["placement"]["shift_m"] == [0.03, -0.05] and spec["placement"]["sink_m"] == 0.02
    assert truth["sweep_spec"]["aim"] == "patient" and truth["sweep_spec"]["speed_m_s"] == 0.2
    assert truth["posture_applied"]["right"]["hand"] == "abdomen" and "pmi_B" in truth
    # the truth file is itself a spec: the same patient again
    rc = cli_main(["simulate", "sweeps", "-o", str(tmp_path / "t.npz"), "--patient-json", str(tmp_path / "s.truth.json"),
                   "--speed-m-s", "0.2", "--sweep-aim", "patient"])
    assert rc == 0
    again = json.loads((tmp_path / "t.truth.json").read_text())
    assert again["patient_spec"] == spec and again["pmi_B"] == pytest.approx(truth["pmi_B"])


@pytest.mark.parametrize("argv, message", [
    (["--population", "holdout:1"], "--population must be"),
    (["--population", "tune:99"], "subjects 0..9"),
    (["--population", "tune:1", "--patient-seed", "3"], "at most one of"),
    (["--patient-seed", "3", "--phantom", "none"], "--patient-seed needs"),
    (["--posture-family", "sides"], "--posture-family goes with --patient-seed"),
    (["--phantom", "tune-04", "--left-arm", "bed:120"], "abduction_deg must be in 0..95"),
    (["--phantom", "tune-04", "--left-arm", "hanging:30"], "--left-arm 'hanging:30'"),
    (["--phantom", "tune-04", "--right-arm", "abdomen:10:0.5:0.1"], "wrist target"),
    (["--phantom", "tune-04", "--sink-m", "0.2"], "--sink-m must be in 0..0.05"),
    (["--phantom", "tune-04", "--breathing-bpm", "90"], "--breathing-bpm must be in 4..40"),
    (["--phantom", "tune-04", "--neck-flexion-deg", "nan"], "--neck-flexion-deg"),
    (["--phantom", "tune-04", "--patient-shift-m", "0.3", "0"], "--patient-shift-m DX"),
    (["--phantom", "tune-42"], "no population body 'tune-42'"),
    (["--patient-json", "{\"body\": \"tune-01\", \"shoe\": 1}"], "unknown patient spec keys: shoe"),
    (["--patient-json", "missing.json"], "no such patient spec file"),
    (["--sweep-aim", "patient", "--lateral-offsets-m", "0.5", "0.1"], "lateral offsets"),
    (["--sweep-aim", "patient", "--phantom", "male_thin"], "need a patient spec"),
])
def test_bad_patient_options_are_one_line_and_exit_2(tmp_path, capsys, argv, message):
    rc = cli_main(["simulate", "sweeps", "-o", str(tmp_path / "x.npz"), *argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "x.npz").exists()


def test_the_world_refuses_a_bad_patient_in_one_line(capsys):
    rc = cli_main(["sim", "--population", "tune:1:x"])
    err = capsys.readouterr().err
    assert rc == 2 and "--population must be" in err and err.count("\n") == 1
