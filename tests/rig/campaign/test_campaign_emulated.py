"""`rig campaign` end to end on the emulated car: a 2-maneuver x 2-controller x 2-repeat campaign, SIGKILLed for
real once its manifest shows three runs done, resumed by the same command, ends with every run done exactly
once; its report groups the repeats as the manifest planned them (each run's run.json agreeing).

Short runs (250 Hz, a 0.6 s maneuver) keep it at two to four minutes on a loaded 2-core machine (most of it the
runs' set-up and close and the SIL prediction). Rate scale 0.25, not 0.5: the car's 20 ms brake watchdog is then
80 ms, and the car process needs half the CPU. At 0.5 one run in eight sometimes aborted on that watchdog on a
loaded machine (3 of 6 tries at load 3-6, and 1 of 2 full-suite runs just after such load), which is the watchdog doing its job, not what
this test is about: the campaign's bookkeeping."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runformat.campaign import read_manifest
from runformat.run import read_run

pytestmark = pytest.mark.hil  # `rig campaign` runs the emulated car in real time over the virtual bus

PLAN = """name = "small"
car = "scale10"
maneuvers = ["fishhook", "jturn"]
speeds_kph = [50.0]
speed_basis = "full-scale"
controllers = ["none", "pid-ltr"]
repeats = 2
seed = 5
emulate_car = "scale10_asbuilt"
rate_scale = 0.25
duration_s = 0.6
require_timing_budget = false
check_window_s = 0.1
"""


def _rig(*argv, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "rig.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, **kw)


def _done(out: Path) -> int:
    try:
        return read_manifest(out).counts()["done"]
    except Exception:  # noqa: BLE001 - not written yet
        return -1


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("campaign")
    plan = tmp / "small.toml"
    plan.write_text(PLAN)
    out = tmp / "out"
    first = _rig("campaign", str(plan), "--out", str(out), "--no-report")
    deadline = time.monotonic() + 400
    try:
        while _done(out) < 3 and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        done_at_kill = _done(out)
        first.send_signal(signal.SIGKILL)
        log1 = first.communicate(timeout=30)[0]
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == -signal.SIGKILL, log1
    killed = read_manifest(out)
    second = _rig("campaign", str(plan), "--out", str(out), "--no-validation")
    log2 = second.communicate(timeout=600)[0]
    return {"out": out, "done_at_kill": done_at_kill, "killed": killed, "log1": log1, "log2": log2,
            "rc2": second.returncode}


def test_a_killed_campaign_resumes_and_ends_with_every_run_exactly_once(killed_and_resumed):
    r = killed_and_resumed
    assert 3 <= r["done_at_kill"] < 8, r["log1"]
    assert r["rc2"] == 0, r["log2"]
    m = read_manifest(r["out"])
    assert len(m.entries) == 8 and all(e.status == "done" for e in m.entries.values())
    before = {i for i, e in r["killed"].entries.items() if e.status == "done"}
    for i, e in m.entries.items():
        done = [a for a in e.attempts if a.status == "done"]
        assert len(done) == 1, (i, e.attempts)
        if i in before:  # a run done before the kill was not run again
            assert e.attempts == r["killed"].entries[i].attempts
    # one run directory per done run; a second only where the kill cut an attempt short
    for i, e in m.entries.items():
        on_disk = sorted(str(p.relative_to(r["out"])) for p in (r["out"] / "runs" / i).iterdir())
        cut = any(a.status == "interrupted" for a in e.attempts)
        assert e.run_dir in on_disk and (len(on_disk) == 1 or (cut and len(on_disk) == 2)), (i, on_disk)
    assert f"{r['done_at_kill']}/8 done" in r["log2"] and "[8/8 done, 0 left]" in r["log2"]


def test_the_report_groups_the_repeats_as_planned(killed_and_resumed):
    out = killed_and_resumed["out"]
    doc = json.loads((out / "report" / "campaign_report.json").read_text())
    m = read_manifest(out)
    tests = {(t["maneuver"], t["speed_kph"], t["controller"]): t for t in doc["tests"]}
    assert sorted(tests) == sorted({("fishhook", 50.0, "none"), ("fishhook", 50.0, "pid-ltr"),
                                    ("jturn", 50.0, "none"), ("jturn", 50.0, "pid-ltr")})
    for key, t in tests.items():
        assert t["runs"] == [f"{key[0]}-50kph-{key[2]}-r1", f"{key[0]}-50kph-{key[2]}-r2"]
        for run_id, run_dir in zip(t["runs"], t["run_dirs"]):
            rec = read_run(out / run_dir)
            assert m.entries[run_id].run_dir == run_dir
            assert (rec.maneuver.name, rec.controller, rec.driven_car.name) == (key[0], key[2], "scale10_asbuilt")
        roll = t["metrics"]["peak_roll_rad"]
        assert roll["car"]["n"] == 2 and roll["car"]["ci95"] is not None
        assert roll["car"]["ci95"][0] <= roll["car"]["mean"] <= roll["car"]["ci95"][1]
        assert roll["sil"] is not None and 0 < roll["sil"] < 0.3
        if key[2] == "pid-ltr":
            assert "effect_vs_none" in t["metrics"]["peak_abs_ltr"] and "sil_effect_pct" in t["metrics"]["peak_abs_ltr"]
    # the controller does what the study is about: closed loop lowers the peak |LTR| on the car and in the SIL
    for man in ("fishhook", "jturn"):
        ltr = tests[(man, 50.0, "pid-ltr")]["metrics"]["peak_abs_ltr"]
        assert ltr["effect_vs_none"]["difference"] < 0 and ltr["sil_effect_pct"] < 0
    assert (out / "report" / "report.html").stat().st_size > 10_000
    assert len(list((out / "report" / "plots").glob("*.png"))) == 2


def test_a_run_filed_under_another_test_is_refused_not_averaged(killed_and_resumed, tmp_path):
    """The broken variant: a manifest whose entry names another test's run (swapped run directories)."""
    import shutil

    from runformat.campaign import write_manifest
    from runformat.run import RunFormatError
    from validation.campaign_report import make_campaign_report
    out = tmp_path / "copy"
    shutil.copytree(killed_and_resumed["out"], out, ignore=shutil.ignore_patterns("report"))
    m = read_manifest(out)
    a, b = m.entries["fishhook-50kph-none-r1"], m.entries["fishhook-50kph-pid-ltr-r1"]
    a.run_dir, b.run_dir = b.run_dir, a.run_dir
    write_manifest(out, m)
    with pytest.raises(RunFormatError, match="its campaign entry fishhook-50kph-none-r1 expected fishhook with none"):
        make_campaign_report(out, out / "report", validate=False)


def test_a_damaged_sil_prediction_stops_the_report_in_one_line_naming_the_field(killed_and_resumed, tmp_path):
    import json
    import shutil

    from runformat.run import RunFormatError
    from validation.campaign_report import make_campaign_report
    out = tmp_path / "copy"
    shutil.copytree(killed_and_resumed["out"], out, ignore=shutil.ignore_patterns("report"))
    path = out / "sil_prediction.json"
    doc = json.loads(path.read_text())
    doc["rows"][0]["estimate"]["peak_abs_ltr"] = None  # a NaN, as strict JSON writes it
    path.write_text(json.dumps(doc))
    with pytest.raises(RunFormatError) as err:
        make_campaign_report(out, out / "report", validate=False)
    assert str(err.value) == f"{path}: rows[0].estimate.peak_abs_ltr: null; expected a finite number"
