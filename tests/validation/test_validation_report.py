"""validation.report and rig report: a logged run in, scores and report files out."""
import json
import re

import pytest
import rerun.chunk

import sim
from rig.cli import main as rig_main
from runlog_factory import make_run, perturbed
from validation.analysis import analyse
from validation.config import ConfigError, config_from_dict, load_config
from validation.report import make_report
from validation.rundir import RunError, load_source
from validation.scores import score_channel

CHANNELS = load_config().channels.report


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    return [make_run(base / f"rep{i}", seed=20 + i) for i in range(3)]


@pytest.fixture(scope="module")
def report(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return make_report(runs, out), out


def test_a_run_compared_with_itself_scores_one(runs):
    a = analyse(load_source(runs[0]), load_config())
    for name in CHANNELS:
        ch = a.measured[name]
        sc = score_channel(name, ch.unit, ch.t_s, ch.values, ch.values.copy())
        assert sc.iso.overall == 1.0 and sc.rmse == 0.0 and sc.pearson_r == pytest.approx(1.0), name


def test_the_nominal_model_predicts_its_own_car(runs):
    a = analyse(load_source(runs[0]), load_config())
    assert a.passed, a.failures
    for name in load_config().channels.key:
        assert a.scores[name].iso.grade == "excellent", (name, a.scores[name].iso)
        assert a.scores[name].nrmse < 0.01
    assert 0 < a.alignment.offset_s < 0.002  # the emulated IMU's 1 ms latency
    assert a.measured.inputs.speed0_mps == pytest.approx(4.39, rel=0.01)


def test_a_perturbed_car_scores_lower(tmp_path, runs):
    car = sim.load_preset("scale10")
    run = make_run(tmp_path / "pert", seed=30, true_params=perturbed(car, roll_stiffness=0.7, c_alpha_front=1.3))
    good = analyse(load_source(runs[0]), load_config())
    bad = analyse(load_source(run), load_config())
    for name in ("roll_rad", "yaw_rate_radps"):
        assert bad.scores[name].iso.overall < good.scores[name].iso.overall - 0.05
    strict = config_from_dict({"pass": {"min_grade": "excellent"}})
    verdict = analyse(load_source(run), strict)
    assert not verdict.passed and any("roll_rad" in f for f in verdict.failures)


@pytest.mark.slow
def test_report_files_exist_and_contain_the_scores(report):
    paths, out = report
    for key in ("html", "markdown", "scores", "rrd"):
        assert paths[key].is_file() and paths[key].stat().st_size > 0
    doc = json.loads(paths["scores"].read_text())
    assert doc["schema"] == "rig-validation/1" and len(doc["runs"]) == 3 and doc["passed"]
    html, md = paths["html"].read_text(), paths["markdown"].read_text()
    assert "data:image/png;base64," in html and "src=\"plots" not in html  # self-contained
    for run in doc["runs"]:
        assert set(run["scores"]) == set(CHANNELS)
        for name, sc in run["scores"].items():
            assert f"{sc['iso18571']['overall']:.3f}" in html and f"{sc['iso18571']['overall']:.3f}" in md
            assert run["scoring"][name]["dtw_band_samples"] == sc["iso18571"]["band_samples"] > 0
    assert set(doc["summary"]) == set(CHANNELS)
    assert doc["summary"]["roll_rad"]["iso_overall"]["std"] >= 0
    assert "Repeated runs" in md and "DTW band" in md and "Resampling" in md
    corridor_plots = [p for p in paths["plots"] if p.stem.startswith("corridor_")]
    assert len(corridor_plots) == len(CHANNELS) and all(p.is_file() for p in corridor_plots)
    for p in corridor_plots:
        assert f"({p.relative_to(out)})" in md


@pytest.mark.slow
def test_rrd_reads_back_with_both_signal_sets(report):
    paths, _ = report
    columns = {}
    for chunk in rerun.chunk.RrdReader(str(paths["rrd"])).stream():
        columns.setdefault(str(chunk.entity_path), 0)
        columns[str(chunk.entity_path)] += chunk.num_rows
    labels = {"rep0", "rep1", "rep2"}
    for name in CHANNELS:
        for side in ("measured", "simulated"):
            for label in labels:
                assert columns.get(f"/{side}/{name}/{label}", 0) > 100, (side, name, label)


@pytest.mark.slow
def test_rig_report_cli_on_a_run_and_on_a_bare_log(runs, tmp_path, capsys):
    assert rig_main(["report", str(runs[0]), "--out", str(tmp_path / "one")]) == 0
    assert "PASS" in capsys.readouterr().out
    assert (tmp_path / "one" / "report.rrd").is_file()
    assert rig_main(["report", str(runs[0] / "frames.log"), "--car", "scale10", "--out", str(tmp_path / "bare")]) == 0
    doc = json.loads((tmp_path / "bare" / "scores.json").read_text())
    assert doc["runs"][0]["steer_onset_s"] == pytest.approx(0.158, abs=0.03)  # found from the steering
    assert rig_main(["report", str(runs[0] / "frames.log"), "--out", str(tmp_path / "x")]) == 2
    assert "needs a car parameter file" in capsys.readouterr().err


@pytest.mark.slow
def test_single_run_rrd_uses_the_plain_entity_paths(runs, tmp_path):
    paths = make_report([runs[1]], tmp_path)
    entities = {str(c.entity_path) for c in rerun.chunk.RrdReader(str(paths["rrd"])).stream()}
    assert {"/measured/roll_rad", "/simulated/roll_rad"} <= entities


@pytest.mark.slow
def test_full_scale_reference_uses_the_scaled_suv(runs, tmp_path):
    paths = make_report([runs[0]], tmp_path, reference="full-scale")
    doc = json.loads(paths["scores"].read_text())
    assert doc["similitude"]["reference"] == "suv"
    assert doc["runs"][0]["model"].startswith("suv-scaled")
    assert doc["runs"][0]["scores"]["roll_rad"]["iso18571"]["overall"] > 0.58


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="unknown key pass.min_grde"):
        config_from_dict({"pass": {"min_grde": "good"}})
    with pytest.raises(ConfigError, match="pass.min_grade 'great'"):
        config_from_dict({"pass": {"min_grade": "great"}})
    with pytest.raises(ConfigError, match="iso18571.band_fraction must be a number"):
        config_from_dict({"iso18571": {"band_fraction": "wide"}})
    with pytest.raises(RunError, match="no frames.log, frames.blf or frames.mf4"):
        load_source(tmp_path)


@pytest.mark.slow
def test_finding_a_log_with_imu_frames_deleted_fails_the_verdict_and_shows_the_gap(tmp_path, runs):
    """0.7 s of IMU frames deleted from a 3.5 s run and `rig report` said PASS, lost = 0."""
    import can

    from fault_streams import write_log
    run = make_run(tmp_path / "cut", seed=20)
    msgs = list(can.LogReader(str(run / "frames.log")))
    t0 = json.loads((run / "run.json").read_text())["t0_epoch_s"]
    kept = [m for m in msgs if not (m.arbitration_id in (0x100, 0x101) and 1.0 <= m.timestamp - t0 < 1.7)]
    assert len(msgs) - len(kept) > 1300
    write_log(kept, run / "frames.log")
    a = analyse(load_source(run), load_config())
    assert not a.passed
    gap = [f for f in a.failures if f.startswith("IMU_ACCEL") or f.startswith("IMU_GYRO")]
    assert len(gap) == 2 and re.search(r"longest 70\d\.\d ms from t = (0\.99\d|1\.00\d) s", gap[0]), a.failures
    lenient = analyse(load_source(run), config_from_dict({"pass": {"max_gap_s": 0.8}}))
    assert not any("gap" in f for f in lenient.failures)
    doc_dir = tmp_path / "rep"
    make_report([run], doc_dir)
    md = next(doc_dir.glob("*.md")).read_text()
    assert re.search(r"IMU_GYRO 1 \(longest 70\d\.\d ms", md) and "FAIL" in md
    with pytest.raises(ConfigError, match="pass.max_gap_s"):
        config_from_dict({"pass": {"max_gap_s": 0.0}})
