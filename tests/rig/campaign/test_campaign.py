"""rig.campaign.campaign without a car: the plan's validation, the seeded order, the manifest's resume (every run done
exactly once across crashes, failures, Ctrl-C, skips and q), the pre-run check on a bus, and the report's
statistics. The campaigns on the emulated car are in test_campaign_emulated.py."""
import dataclasses
import math
import threading
import uuid

import numpy as np
import pytest
from scipy import stats

from rig.campaign import campaign as camp
from runformat.campaign import read_manifest
from rollover.settings import ConfigError
from validation.campaign_report import Interval, estimate_peaks, welch_difference
from repo_paths import REPO

PLAN = """name = "t"
car = "scale10"
maneuvers = ["fishhook", "jturn"]
speeds_kph = [40.0, 50.0]
controllers = ["none", "pid-ltr", "fuzzy"]
repeats = 3
seed = 11
"""


def plan_file(tmp_path, text=PLAN, name="plan.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("change, message", [
    ('controllers = ["none", "pid"]', "controllers: expected each one of none, pid-ltr, pid-roll, fuzzy, got 'pid'"),
    ('maneuvers = ["fishhook", "fishhook"]', "maneuvers: expected no value twice"),
    ('maneuvers = ["human"]', "maneuvers: expected each one of coast-down, double-lane-change, fishhook, jturn, "
                               "sine-with-dwell, steady-circle, step-steer, straight-braking or a FILE.csv, got 'human'"),
    ("repeats = 0", "repeats: expected an integer 1..100, got 0"),
    ('repeats = "3"', "repeats must be an integer"),
    ("speeds_kph = [-5.0]", r"speeds_kph: expected each in \(0, 200\] km/h, got -5.0"),
    ('speed_basis = "froude"', "speed_basis: expected auto, car or full-scale"),
    ("speeds_kph = []", "speeds_kph: expected a non-empty list"),
    ("colour = 1", "unknown key colour"),
])
def test_a_bad_plan_is_refused_with_the_file_key_and_value(tmp_path, change, message):
    key = change.split(" =")[0]
    lines = [ln for ln in PLAN.splitlines() if not ln.startswith(key + " ")] + [change]
    path = plan_file(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=message) as err:
        camp.load_plan(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_missing_key_and_a_missing_file_are_named(tmp_path):
    with pytest.raises(ConfigError, match="missing key seed"):
        camp.load_plan(plan_file(tmp_path, PLAN.replace("seed = 11\n", "")))
    with pytest.raises(ConfigError, match="campaign plan .*nope.toml does not exist"):
        camp.load_plan(tmp_path / "nope.toml")


def test_the_shipped_seed_study_is_the_seed_reports_study():
    loaded = camp.load_plan(REPO / "campaigns" / "seed-study.toml")
    plan = loaded.plan
    assert (plan.car, plan.maneuvers, plan.speeds_kph, plan.speed_basis) == (
        "scale10", ("fishhook", "jturn"), (40.0, 50.0), "full-scale")
    assert plan.controllers == ("none", "pid-ltr", "fuzzy") and plan.repeats >= 2 and not plan.emulated
    assert len(camp.planned_runs(plan)) == 2 * 2 * 3 * plan.repeats


def test_the_order_is_every_run_once_shuffled_by_the_seed(tmp_path):
    plan = camp.load_plan(plan_file(tmp_path)).plan
    order = [e.id for e in camp.planned_runs(plan)]
    assert len(order) == len(set(order)) == 36
    assert order == [e.id for e in camp.planned_runs(plan)]  # reproducible
    other = [e.id for e in camp.planned_runs(dataclasses.replace(plan, seed=12))]
    assert sorted(other) == sorted(order) and other != order
    # randomised, not blocked: the controllers are spread over the campaign (no controller's runs all at the end)
    positions = {c: [i for i, e in enumerate(camp.planned_runs(plan)) if e.controller == c] for c in plan.controllers}
    assert all(min(p) < 12 and max(p) > 24 for p in positions.values())


class FakeCar:
    """An `execute` that records each run it was asked for in a run directory, failing or dying on cue."""

    def __init__(self, campaign_dir, fail=(), crash_at=None, interrupt_at=None):
        self.dir, self.fail, self.crash_at, self.interrupt_at = campaign_dir, set(fail), crash_at, interrupt_at
        self.calls = []

    def __call__(self, entry):
        self.calls.append(entry.id)
        n = len(self.calls)
        run_dir = self.dir / "runs" / entry.id / f"attempt{sum(c == entry.id for c in self.calls)}"
        run_dir.mkdir(parents=True)
        if n == self.crash_at:
            raise SystemExit("power cut")  # not an Exception: the campaign process dies here
        if n == self.interrupt_at:
            return camp.RunReport(run_dir, False, "interrupted (Ctrl-C)", interrupted=True)
        if entry.id in self.fail:
            self.fail.discard(entry.id)
            return camp.RunReport(run_dir, False, "aborted: the car did not arm")
        return camp.RunReport(run_dir, True, "complete")


def _campaign(tmp_path, text=PLAN):
    loaded = camp.load_plan(plan_file(tmp_path, text))
    out = tmp_path / "campaign"
    return loaded, out, camp.open_campaign(loaded, out)


def test_crash_failure_and_ctrl_c_never_lose_a_done_run_and_each_run_is_done_once(tmp_path):
    loaded, out, manifest = _campaign(tmp_path)
    order = manifest.order
    car = FakeCar(out, fail={order[1]}, crash_at=4)
    with pytest.raises(SystemExit):
        camp.run_campaign(manifest, out, execute=car)
    m = read_manifest(out)  # what a crash leaves on disk
    assert [m.entries[i].status for i in order[:4]] == ["done", "failed", "done", "running"]
    car.interrupt_at = 7  # the resumed campaign: run 4 again (it was left running), then Ctrl-C in the 3rd
    result = camp.run_campaign(camp.open_campaign(loaded, out), out, execute=car)
    assert result.stopped and not result.complete
    assert car.calls[4:7] == [order[1], order[3], order[4]]  # the failed one, the crashed one, then on
    m = read_manifest(out)
    assert m.entries[order[3]].attempts[0].status == "interrupted" and m.entries[order[3]].status == "done"
    assert m.entries[order[4]].status == "interrupted"
    result = camp.run_campaign(camp.open_campaign(loaded, out), out, execute=car)
    assert result.complete and result.done == 36
    m = read_manifest(out)
    done_attempts = [a for e in m.entries.values() for a in e.attempts if a.status == "done"]
    assert len(done_attempts) == 36 and all(e.status == "done" for e in m.entries.values())
    assert sorted(set(car.calls)) == sorted(order) and len(car.calls) == 36 + 3  # 3 runs attempted twice
    for e in m.entries.values():
        assert (out / e.run_dir).is_dir() and e.run_dir == e.attempts[-1].run_dir
    assert camp.run_campaign(camp.open_campaign(loaded, out), out, execute=car).attempted == 0


def test_a_manifest_that_is_not_saved_would_repeat_done_runs(tmp_path, monkeypatch):
    """The broken variant: without the manifest's rewrite after each run, a resumed campaign runs done runs again,
    which the exactly-once check above would catch."""
    loaded, out, manifest = _campaign(tmp_path)
    monkeypatch.setattr(camp, "write_manifest", lambda *a, **k: None)
    car = FakeCar(out, crash_at=4)
    with pytest.raises(SystemExit):
        camp.run_campaign(manifest, out, execute=car)
    camp.run_campaign(camp.open_campaign(loaded, out), out, execute=car)
    assert len(car.calls) > 36 + 1 and len(set(car.calls[:3]) & set(car.calls[4:])) == 3


def test_another_plan_cannot_resume_a_campaign_and_a_used_directory_is_refused(tmp_path):
    loaded, out, _ = _campaign(tmp_path)
    changed = camp.load_plan(plan_file(tmp_path, PLAN.replace("repeats = 3", "repeats = 2"), "other.toml"))
    with pytest.raises(camp.CampaignError, match="made from another plan"):
        camp.open_campaign(changed, out)
    with pytest.raises(camp.CampaignError, match="another plan"):
        camp.open_campaign(camp.load_plan(loaded.path, emulate_car="scale10_asbuilt"), out)
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("")
    with pytest.raises(camp.CampaignError, match="not empty and no manifest.json"):
        camp.open_campaign(loaded, tmp_path / "used")


def test_the_operator_skips_and_stops(tmp_path):
    loaded, out, manifest = _campaign(tmp_path)
    answers = iter(["", "s", "", "q"])
    seen = []

    def prompt(entry, done, total, finding):
        seen.append((entry.id, done, total))
        return next(answers)

    car = FakeCar(out)
    result = camp.run_campaign(manifest, out, execute=car, prompt=prompt)
    order = manifest.order
    assert car.calls == [order[0], order[2]] and result.stopped == "the operator stopped the campaign (q)"
    assert seen[:3] == [(order[0], 0, 36), (order[1], 1, 36), (order[2], 1, 36)]
    m = read_manifest(out)
    assert m.entries[order[1]].status == "skipped" and m.counts()["done"] == 2
    camp.run_campaign(camp.open_campaign(loaded, out), out, execute=car)  # a skipped run stays to be done
    assert car.calls[2] == order[1] and read_manifest(out).counts()["done"] == 36


@pytest.mark.hil
def test_a_failed_pre_run_check_fails_the_run_without_running_it_on_the_emulated_car(tmp_path):
    loaded, out, manifest = _campaign(tmp_path)
    bad = camp.CheckResult("ESTOP", 7.4, (), 10, 0, 0, "ACTIVE", None, ("car state ESTOP",))
    good = dataclasses.replace(bad, car_state="DISARMED", problems=())
    checks = iter([bad] + [good] * 40)
    lasts = []

    def check(last):
        lasts.append(last)
        return next(checks)

    car = FakeCar(out)
    result = camp.run_campaign(manifest, out, execute=car, check=check)
    assert manifest.order[0] not in car.calls and result.failed == [manifest.order[0]]
    assert lasts[0] is None and lasts[1].startswith(f"{manifest.order[0]}: failed (pre-run check: car state ESTOP")
    assert read_manifest(out).entries[manifest.order[0]].attempts[0].check["car_state"] == "ESTOP"


def test_progress_counts_down_with_an_eta(tmp_path):
    loaded, out, manifest = _campaign(tmp_path, PLAN.replace("repeats = 3", "repeats = 1"))
    lines = []
    camp.run_campaign(manifest, out, execute=FakeCar(out), progress=lines.append)
    heads = [ln for ln in lines if ln.startswith("[") and "next:" in ln]
    assert heads[0].startswith("[0/12 done, 12 left, ETA -]") and heads[5].startswith("[5/12 done, 7 left, ETA ")
    assert lines[-1] == "[12/12 done, 0 left]"


# ---- the pre-run check on a bus ------------------------------------------------------------------

@pytest.mark.hil
def test_the_pre_run_check_reads_the_cars_state_battery_and_the_bus():
    import sim
    from firmware_proto.codec import Codec
    from rig.hil.busconfig import BusConfig
    from rig.hil.harness import emulated_car
    cfg = BusConfig.parse(f"virtual:check-{uuid.uuid4().hex[:8]}")
    bus = cfg.open()
    try:
        assert camp.listen_check(bus, 0.1).problems == ("no valid CAR_STATUS within 0.1 s",)  # no car
        with emulated_car(params=sim.load_preset("scale10"), bus_config=cfg):
            found = camp.listen_check(bus, 0.3, last_run="x: done")
            assert found.ok, found.line()
            assert found.car_state in ("DISARMED", "BOOT") and 6.6 < found.battery_V < 9 and found.frames > 20
            strict = camp.listen_check(bus, 0.3, min_battery_V=found.battery_V + 1.0)
            assert strict.problems and "battery" in strict.problems[0]
            # a frame that fails the contract's CRC is counted as bus trouble
            other = cfg.open()
            codec = Codec()
            values = {s: 0.0 for s in codec.spec("CAR_STATUS").signals} | {"state": 1, "battery_V": 7.4}
            msg = codec.encode("CAR_STATUS", values, 0)
            msg.data[0] ^= 0xFF
            stop = threading.Event()

            def inject():
                while not stop.is_set():
                    other.send(msg)
                    stop.wait(0.02)
            t = threading.Thread(target=inject, daemon=True)
            t.start()
            try:
                noisy = camp.listen_check(bus, 0.3)
            finally:
                stop.set()
                t.join()
                other.shutdown()
            assert noisy.rejected > 0 and any("failed the contract's checks" in p for p in noisy.problems)
    finally:
        bus.shutdown()


# ---- the report's statistics ---------------------------------------------------------------------

def test_the_t_interval_and_the_welch_difference_match_scipy():
    rng = np.random.default_rng(3)
    a, b = rng.normal(2.0, 0.3, 5), rng.normal(1.5, 0.6, 4)
    iv = Interval.of(a)
    lo, hi = stats.t.interval(0.95, len(a) - 1, loc=np.mean(a), scale=stats.sem(a))
    assert iv.n == 5 and iv.ci95 == pytest.approx((lo, hi))
    assert Interval.of([1.0]).ci95 is None and Interval.of([1.0]).mean == 1.0
    d = welch_difference(a, b)
    res = stats.ttest_ind(a, b, equal_var=False)
    ci = res.confidence_interval(0.95)
    assert d["difference"] == pytest.approx(np.mean(a) - np.mean(b)) and d["ci95"] == pytest.approx([ci.low, ci.high])


def test_estimate_peaks_are_absolute_maxima_and_speed_lost():
    p = estimate_peaks([0.0, -0.2, 0.1], [0.1, 0.5, -0.7], [1.0, -3.0, 2.0], [5.0, 4.5, 4.0])
    assert p == {"peak_roll_rad": 0.2, "peak_abs_ltr": 0.7, "peak_roll_rate_radps": 3.0, "speed_lost_mps": 1.0}
    assert all(math.isnan(v) for v in estimate_peaks([], [], [], []).values())


def test_the_cli_names_a_bad_plan_in_one_line_and_refuses_a_changed_plan(tmp_path, capsys):
    from rig.cli import main
    bad = plan_file(tmp_path, PLAN.replace('"fuzzy"', '"fuzy"'), "bad.toml")
    assert main(["campaign", str(bad), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rig campaign: error: ") and "fuzy" in err and "\n" not in err
    assert not (tmp_path / "c").exists()  # nothing written for a bad plan
    good = plan_file(tmp_path)
    camp.open_campaign(camp.load_plan(good), tmp_path / "c")
    assert main(["campaign", str(good), "--out", str(tmp_path / "c"), "--rate-scale", "0.5", "--no-report"]) == 2
    assert "made from another plan" in capsys.readouterr().err


def test_run_peaks_read_the_trace_run_json_names(tmp_path):
    """The campaign report reads the trace file run.json names (confined to the run directory), not a fixed
    'trace.arrow': a run whose trace has another name gives its peaks."""
    import json

    import pyarrow as pa

    from runformat.trace_schema import TRACE_SCHEMA, TraceBuffer, record_batch
    from runlog_factory import make_run
    from validation.campaign_report import run_peaks
    run = make_run(tmp_path / "run")
    buf = TraceBuffer(4)
    buf.n = 4
    cols = buf.columns
    cols["phase"][:] = 4  # maneuver
    cols["roll_est_rad"][:] = [0.01, -0.05, 0.02, 0.0]
    with pa.OSFile(str(run / "my_trace.arrow"), "wb") as f, pa.ipc.new_file(f, TRACE_SCHEMA) as w:
        w.write_batch(record_batch(buf.take()))
    doc = json.loads((run / "run.json").read_text())
    doc["files"]["trace"] = "my_trace.arrow"
    (run / "run.json").write_text(json.dumps(doc))
    assert run_peaks(run)["peak_roll_rad"] == pytest.approx(0.05)


def test_a_csv_maneuvers_run_id_is_a_file_name_not_a_path():
    """A plan's CSV steering profile names its runs by the file's stem and a hash of the path: no separator in the id
    (the id names the run's directory under the campaign's), and two profiles of one stem do not collide."""
    a, b = camp.run_id("../up/profile.csv", 50, "none", 1), camp.run_id("other/profile.csv", 50, "none", 1)
    assert "/" not in a and ".." not in a and a.startswith("profile-") and a != b
    assert camp.run_id("fishhook", 50, "pid-ltr", 2) == "fishhook-50kph-pid-ltr-r2"
