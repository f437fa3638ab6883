"""Report fixes: repeats averaged only when they are repeats, peaks of the same lobe, the alignment sentence's
sign, received frames counted by direction, a cut log as a verdict warning, a light `validation.iso18571`."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

import sim
from runlog_factory import HANDWHEEL_03G_RAD, make_run
from validation.report import alignment_sentence, make_report
from validation.scores import same_lobe_peak, score_channel

CAR = sim.load_preset("scale10")


@pytest.mark.slow
def test_a_fishhook_and_a_jturn_are_reported_side_by_side(tmp_path):
    hook = make_run(tmp_path / "hook", seed=41)
    jturn = make_run(tmp_path / "jturn", seed=42,
                     maneuver=sim.jturn(CAR, 4.0, handwheel_03g_rad=HANDWHEEL_03G_RAD, duration_s=2.0))
    again = make_run(tmp_path / "hook2", seed=43)
    doc = json.loads(make_report([hook, jturn, again], tmp_path / "report")["scores"].read_text())
    assert "summary" not in doc and "maneuver" in doc["not_averaged"]
    groups = {tuple(g["runs"]): "summary" in g for g in doc["repeat_groups"]}
    assert groups == {("hook", "hook2"): True, ("jturn",): False}  # the two fishhooks are repeats
    md = (tmp_path / "report" / "report.md").read_text()
    assert "Not averaged" in md and "## Repeated runs: hook, hook2" in md


def test_the_simulated_peak_is_taken_from_the_measured_lobe():
    t = np.linspace(0, 2, 2001)
    measured = 5.51 * np.exp(-((t - 0.5) / 0.1) ** 2) - 5.0 * np.exp(-((t - 1.2) / 0.1) ** 2)
    simulated = 5.3 * np.exp(-((t - 0.52) / 0.1) ** 2) - 5.49 * np.exp(-((t - 1.22) / 0.1) ** 2)
    pm, tm, ps, tp = same_lobe_peak(t, measured, simulated)
    assert (pm, ps) == (pytest.approx(5.51, abs=1e-3), pytest.approx(5.3, abs=1e-3))
    assert tp - tm == pytest.approx(0.02, abs=2e-3)
    # the broken variant (each side's own largest |value|) compares +5.51 with -5.49, 0.7 s apart
    k = int(np.argmax(np.abs(simulated)))
    assert simulated[k] == pytest.approx(-5.49, abs=1e-3) and t[k] - tm > 0.6
    sc = score_channel("ay_mps2", "m/s^2", t, measured, simulated)
    assert sc.peak_simulated == pytest.approx(5.3, abs=1e-3) and sc.peak_time_error_s == pytest.approx(0.02, abs=2e-3)


def test_the_alignment_sentence_follows_the_sign():
    late = alignment_sentence({"offset_s": 0.0012, "channel": "roll_rate_radps", "correlation": 0.99})
    early = alignment_sentence({"offset_s": -0.0012, "channel": "roll_rate_radps", "correlation": 0.99})
    assert "moved 1.20 ms later" in late and "lags" in late
    assert "moved 1.20 ms earlier" in early and "leads" in early


@pytest.mark.slow
def test_received_counts_only_frames_from_the_car_and_a_cut_log_warns(tmp_path):
    import can
    whole = make_run(tmp_path / "whole", seed=44)
    doc = json.loads(make_report([whole], tmp_path / "r1")["scores"].read_text())
    total = doc["runs"][0]["frames"]["total"]
    frames = list(can.LogReader(str(whole / "frames.log")))
    assert total["received_from_car"] == sum(1 for m in frames if m.is_rx)
    assert total["sent_by_rig"] == sum(1 for m in frames if not m.is_rx) > 0
    assert total["received_from_car"] + total["sent_by_rig"] == total["received"]
    assert doc["runs"][0]["warnings"] == []
    run = make_run(tmp_path / "cut", seed=44, cut_last_line=True)
    doc = json.loads(make_report([run], tmp_path / "report")["scores"].read_text())
    assert any("cut line" in w for w in doc["runs"][0]["warnings"])
    assert "WARNING: the log ends in a cut line" in (tmp_path / "report" / "report.md").read_text()


@pytest.mark.slow
def test_importing_the_rating_alone_stays_light():
    code = ("import sys, validation.iso18571; "
            "print(sorted(m for m in ('matplotlib', 'rerun', 'validation.report') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.slow
def test_the_report_names_the_identified_car_file_it_used_with_its_hash(tmp_path):
    """`rig report --car X_identified.toml`: the report says which car file (path and parameter SHA-256)."""
    from rig.cli import main as rig_main
    from runformat import params_sha256
    run = make_run(tmp_path / "hook", seed=44)
    car = dataclasses.replace(CAR, name="scale10_identified")
    car_file = tmp_path / "scale10_identified.toml"
    car_file.write_text(sim.params_to_toml(car))
    assert rig_main(["report", str(run), "--car", str(car_file), "--out", str(tmp_path / "rep")]) in (0, 1)
    digest = params_sha256(sim.params_to_dict(sim.load_params(car_file)))
    md = (tmp_path / "rep" / "report.md").read_text()
    doc = json.loads((tmp_path / "rep" / "scores.json").read_text())
    assert doc["runs"][0]["car_file"] == {"name": "scale10_identified", "source": str(car_file), "sha256": digest}
    assert f"scale10_identified from {car_file}, parameters SHA-256 {digest[:16]}" in md
    nominal = json.loads(make_report([run], tmp_path / "rep0")["scores"].read_text())["runs"][0]["car_file"]
    assert nominal["name"] == "scale10" and nominal["sha256"] != digest


@pytest.mark.slow
def test_the_first_screen_summarises_every_run_with_its_verdict(tmp_path):
    """A report of a passing and a failing run: its first section is the summary across runs with each run's
    verdict; the per-run sections come after it, the log path relative to the report, the LTR axis named."""
    import sim
    from runlog_factory import HANDWHEEL_03G_RAD, perturbed
    car = sim.load_preset("scale10")
    man = sim.fishhook(car, 4.39, handwheel_03g_rad=HANDWHEEL_03G_RAD, duration_s=1.5)
    good = make_run(tmp_path / "good", maneuver=man, seed=1)
    bad = make_run(tmp_path / "bad", maneuver=man, seed=2, true_params=perturbed(car, roll_stiffness=0.6,
                                                                                  roll_damping=0.5))
    paths = make_report([good, bad], tmp_path / "out")
    md = paths["markdown"].read_text()
    doc = json.loads(paths["scores"].read_text())
    assert [r["passed"] for r in doc["runs"]] == [True, False]
    head = md[:md.index("## Run 1")]
    assert "FAIL: 1 of 2 runs pass" in head and "## Summary" in head
    assert "good: PASS" in head and "bad: FAIL (" in head
    assert "roll angle peak (deg)" in head and "LTR peak (-)" in head
    assert "- **log**: ../good/frames.log" in md
    html_text = paths["html"].read_text()
    assert html_text.index("Summary") < html_text.index("Run 1")
    from validation.report import axis_label
    assert axis_label("ltr_est", "1") == "LTR (-)" and axis_label("roll_rad", "rad") == "roll angle (deg)"
