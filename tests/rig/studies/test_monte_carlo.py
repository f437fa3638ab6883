"""Monte Carlo study: uncertainty files, seeded correlated sampling, chunk independence, the summary."""
import dataclasses
import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

import sim
from rig.studies.monte_carlo import Study, chunks, run_study, summarize, wilson, write_study
from rig.control.sensors import reference_sensors
from rig.studies.uncertainty import (Correlation, Parameter, Uncertainty, apply, check_relative, default_uncertainty,
                            load_uncertainty)
from rollover.settings import ConfigError

SUV = sim.load_preset("suv")


def small_study(n=4, **kw):
    kw = {"speeds_kph": (60.0,), "controllers": ("none", "pid-ltr"), "seed": 7, "duration_s": 2.5} | kw
    return Study("suv", default_uncertainty("suv"), n, **kw)


def test_shipped_uncertainties_load_and_give_valid_cars():
    for car in ("suv", "scale10"):
        u = default_uncertainty(car)
        params = sim.load_preset(car)
        for row in u.sample(50, 3):
            variant, sensors = apply(params, reference_sensors(params), u, row)
            m = variant.mass
            assert m.total_kg == pytest.approx(m.sprung_kg + m.unsprung_front_kg + m.unsprung_rear_kg)
    with pytest.raises(ConfigError, match="no shipped uncertainty for car 'van'"):
        default_uncertainty("van")


def test_sampling_is_seeded_bounded_and_correlated():
    u = default_uncertainty("suv")
    a, b, c = u.sample(4000, 1), u.sample(4000, 1), u.sample(4000, 2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    for i, p in enumerate(u.parameter):
        assert a[:, i].min() >= p.min and a[:, i].max() <= p.max
    names = u.names
    rho = np.corrcoef(a[:, names.index("mass.sprung_kg")], a[:, names.index("geometry.sprung_cg_height_m")])[0, 1]
    assert rho == pytest.approx(0.6, abs=0.05)
    free = np.corrcoef(a[:, names.index("mass.sprung_kg")], a[:, names.index("tire.mu")])[0, 1]
    assert abs(free) < 0.05
    mu = a[:, names.index("tire.mu")]
    assert mu.mean() == pytest.approx(0.95, abs=0.01) and mu.std() == pytest.approx(0.2 / math.sqrt(12), rel=0.05)


def test_truncated_normal_keeps_its_mean_and_bounds():
    p = Parameter("tire.mu", "normal", mean=0.8, std=0.1, min=0.75, max=1.0)
    x = p.quantile(np.random.default_rng(0).uniform(size=20000))
    assert x.min() >= 0.75 and x.max() <= 1.0
    assert x.mean() > 0.8  # the cut-off lower tail moves the mean up


@pytest.mark.parametrize("text, message", [
    ('car="suv"\n[[parameter]]\nname="tire.mu"\ndistribution="gamma"\nmin=0.1\nmax=1.0\n', "distribution 'gamma'"),
    ('car="suv"\n[[parameter]]\nname="tire.mu"\ndistribution="uniform"\nmin=1.0\nmax=0.5\n', "min 1.0 must be < max"),
    ('car="suv"\n[[parameter]]\nname="tire.mu"\ndistribution="normal"\nmean=1.0\nstd=0.0\n', "std > 0"),
    ('car="suv"\n[[parameter]]\nname="tyre.mu"\ndistribution="uniform"\nmin=0.5\nmax=1.0\n', "parameter 'tyre.mu'"),
    ('car="suv"\n[[parameter]]\nname="tire.mu"\ndistribution="uniform"\nmin=0.5\nmax=1.0\n'
     '[[correlation]]\na="tire.mu"\nb="brake.delay_s"\nrho=0.5\n', "correlation names 'brake.delay_s'"),
    ('car="suv"\n[[parameter]]\nname="tire.mu"\ndistribution="uniform"\nmin=0.5\nmax=1.0\nwidth=3\n',
     "unknown key parameter\\[0\\].width"),
])
def test_bad_uncertainty_files_are_named(tmp_path, text, message):
    path = tmp_path / "u.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_uncertainty(path)


def test_inconsistent_correlations_are_refused():
    ps = tuple(Parameter(n, "uniform", min=0.5, max=1.0, relative=True)
               for n in ("tire.mu", "mass.sprung_kg", "inertia.roll_sprung_kgm2"))
    cs = (Correlation("tire.mu", "mass.sprung_kg", 0.9), Correlation("mass.sprung_kg", "inertia.roll_sprung_kgm2", 0.9),
          Correlation("tire.mu", "inertia.roll_sprung_kgm2", -0.9))
    with pytest.raises(ValueError, match="not positive definite"):
        Uncertainty("suv", ps, cs)


def test_a_parameter_the_car_lacks_is_named():
    u = Uncertainty("suv", (Parameter("tire.grip", "uniform", min=0.5, max=1.0),))
    with pytest.raises(ConfigError, match="has no number tire.grip"):
        apply(SUV, reference_sensors(SUV), u, np.array([0.7]))


def test_wilson_interval():
    lo, hi = wilson(0, 40)
    assert lo == 0.0 and hi == pytest.approx(0.0876, abs=1e-4)
    lo, hi = wilson(20, 40)
    assert (lo, hi) == pytest.approx((0.3520, 0.6480), abs=1e-4)  # textbook value for 20 of 40
    assert wilson(3, 10) == pytest.approx((0.1078, 0.6032), abs=1e-4)
    with pytest.raises(ValueError):
        wilson(0, 0)


@pytest.mark.slow
def test_table_does_not_depend_on_the_chunking(tmp_path):
    study = small_study()
    a = run_study(study, chunk_size=3, progress=False)
    b = run_study(study, chunk_size=8, progress=False)
    assert a.equals(b)
    assert a.column("run").to_pylist() == list(range(study.n_runs))
    assert sorted(set(a.column("controller").to_pylist())) == ["none", "pid-ltr"]
    seeds = a.column("seed").to_numpy()
    assert np.all(seeds[::2] == seeds[1::2])  # both controllers of a variant see the same noise
    other = run_study(dataclasses.replace(study, seed=8), chunk_size=8, progress=False)
    assert not np.array_equal(other.column("peak_roll_rad").to_numpy(), a.column("peak_roll_rad").to_numpy())
    written = write_study(a, tmp_path)
    back = pq.read_table(tmp_path / "runs.parquet")
    assert back.equals(a)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [c["controller"] for c in summary["cases"]] == ["none", "pid-ltr"]
    assert "Wilson 95 %" in (tmp_path / "summary.md").read_text()
    assert "data:image/png;base64," in (tmp_path / "report.html").read_text()
    assert all(p.exists() and p.parent == tmp_path for p in written)


def test_summary_counts_lifts():
    study = small_study(n=6, speeds_kph=(75.0,), controllers=("none",))
    table = run_study(study, chunk_size=4, progress=False)
    (row,) = summarize(table)
    lifts = int(np.sum(table.column("two_wheel_lift").to_numpy()))
    assert row["lifts"] == lifts > 0 and row["p_lift"] == lifts / 6
    lo, hi = row["p_lift_ci95"]
    assert lo <= row["p_lift"] <= hi
    assert chunks(study, 4)[-1].count == 2


@pytest.mark.slow
def test_lift_speed_sweep_brackets_each_variants_threshold(tmp_path):
    from rig.studies.monte_carlo_sweep import lift_speeds, write_lift_speeds
    from rig.studies.sil_batch import Lane, run_lanes
    from rig.studies.monte_carlo import _maneuver
    study = small_study(n=3, speeds_kph=(60.0, 80.0), controllers=("none", "pid-ltr"), duration_s=3.0)
    table = lift_speeds(study, resolution_kph=5.0, chunk_size=4, progress=False)
    assert table.num_rows == 6
    again = lift_speeds(study, resolution_kph=5.0, chunk_size=16, progress=False)
    assert table.equals(again)
    lift = table.column("lift_speed_kph").to_pylist()
    safe = table.column("highest_safe_kph").to_pylist()
    assert any(v is not None for v in lift)
    u = study.uncertainty
    values = u.sample(study.n_variants, study.seed)
    for row, (speed, below) in enumerate(zip(lift, safe)):
        if speed is None or below is None:
            continue
        assert 0.0 < speed - below <= 5.0
        variant = table.column("variant")[row].as_py()
        params, sensors = apply(SUV, reference_sensors(SUV), u, values[variant])
        seed = table.column("seed")[row].as_py()
        k = table.column("controller")[row].as_py()
        lanes = [Lane(params, _maneuver("suv", "fishhook", s, 3.0), k, sensors=sensors, seed=seed)
                 for s in (below, speed)]
        assert run_lanes(lanes).two_wheel_lift.tolist() == [False, True]
    written = write_lift_speeds(table, tmp_path)
    assert "lift speed p5 / p50 / p95" in (tmp_path / "lift_speeds.md").read_text()
    assert all(p.exists() for p in written)


def test_cli_monte_carlo_errors_are_one_line(tmp_path, capsys):
    from rig.cli import main
    assert main(["sil", "--monte-carlo", "0"]) == 2
    assert "argument --monte-carlo: expected an integer in [1, 1e+06] (car variants), got '0'" in capsys.readouterr().err
    assert main(["sil", "--monte-carlo", "2", "--compare"]) == 2
    assert "combines with --sweep, not with --compare" in capsys.readouterr().err
    assert main(["sil", "--monte-carlo", "2", "--uncertainty", str(tmp_path / "none.toml")]) == 2
    assert "none.toml does not exist" in capsys.readouterr().err
    assert main(["sil", "--monte-carlo", "2", "--chunk-size", "0"]) == 2
    assert "argument --chunk-size: expected an integer in [1, 65536]" in capsys.readouterr().err


def test_cli_monte_carlo_writes_its_outputs_in_the_folder(tmp_path, capsys):
    from rig.cli import main
    out = tmp_path / "mc"
    assert main(["sil", "--car", "suv", "--monte-carlo", "2", "--mc-controllers", "none", "--duration-s", "1.5",
                 "--processes", "1", "--out", str(out)]) == 0
    assert "P(lift)" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["mc_fishhook_50kph.png", "report.html", "runs.parquet",
                                                    "summary.json", "summary.md"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mc"]


@pytest.mark.slow
def test_executor_choice_follows_the_scheduler_variable():
    from rig.studies.engine import InProcess, make_executor
    assert isinstance(make_executor(1, environ={}), InProcess)
    from rollover.errors import InputError
    # a named scheduler is used, not a local cluster: nobody listens there
    with pytest.raises(InputError, match="DASK_SCHEDULER_ADDRESS tcp://127.0.0.1:9: no Dask scheduler answered"):
        make_executor(2, environ={"DASK_SCHEDULER_ADDRESS": "tcp://127.0.0.1:9"}, connect_timeout_s=2)


@pytest.mark.slow
@pytest.mark.parametrize("quiet", [False, True])
def test_progress_bars_follow_the_cli_verbosity(quiet, tmp_path, capsys):
    """-q silences the Monte Carlo bar (it used to draw regardless); the default shows it."""
    from rig.cli import main
    argv = ["sil", "--monte-carlo", "2", "--mc-speeds-kph", "40", "--mc-controllers", "none", "--processes", "1",
            "--out", str(tmp_path / "mc")] + (["-q"] if quiet else [])
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert ("Monte Carlo:" in err) is not quiet, err


def test_the_sil_study_bar_is_off_when_its_logger_is_quiet(capsys):
    import logging

    from rig.studies.engine import InProcess
    from rig.studies.sil_study import Case, run_cases

    cases = [Case("scale10", "jturn", 40.0, "none")]
    for level, shown in ((logging.WARNING, False), (logging.INFO, True)):
        logging.getLogger("rig.studies.sil_study").setLevel(level)
        try:
            run_cases(cases, series=False, executor=InProcess(), desc="bar-check")
        finally:
            logging.getLogger("rig.studies.sil_study").setLevel(logging.NOTSET)
        assert ("bar-check" in capsys.readouterr().err) is shown


class _Recording:
    """An in-process executor that records the chunks it was given."""

    def __init__(self):
        self.ran = []

    def map_unordered(self, fn, items):
        for item in items:
            self.ran.append(item.index)
            yield fn(item)


def _reaching_impossible_cars():
    # CG height x N(1, 0.6) without bounds: about 5 % of the variants have a negative CG height
    return Uncertainty("suv", (Parameter("geometry.sprung_cg_height_m", "normal", relative=True, mean=1.0, std=0.6),))


def test_an_uncertainty_that_reaches_impossible_cars_is_refused_before_any_chunk_runs():
    study = Study("suv", _reaching_impossible_cars(), 60, controllers=("none",), duration_s=1.0)
    executor = _Recording()
    with pytest.raises(ConfigError, match=r"variant \d+ of 60 \(seed 0: geometry.sprung_cg_height_m = x-[0-9.]+\) is "
                                          r"no valid car: .*sprung_cg_height_m must be positive"):
        run_study(study, executor, chunk_size=4, progress=False)
    assert executor.ran == []


def test_without_the_variant_check_the_study_fails_in_a_worker_after_chunks_ran(monkeypatch):
    """The broken variant (no check before the chunks go out): chunks run, then a worker fails on the bad car."""
    import rig.studies.monte_carlo as mc
    monkeypatch.setattr(mc, "check_variants", lambda study, values: None)
    study = Study("suv", _reaching_impossible_cars(), 60, controllers=("none",), duration_s=1.0)
    executor = _Recording()
    with pytest.raises(ConfigError, match="variant of suv"):
        run_study(study, executor, chunk_size=4, progress=False)
    assert len(executor.ran) > 1  # work done, then lost


def test_a_normal_with_an_infinite_std_is_refused():
    with pytest.raises(ValueError, match="std > 0"):
        Parameter("tire.mu", "normal", mean=0.9, std=math.inf, min=0.5, max=1.2)


@pytest.mark.parametrize("name", ["brake.delay_s", "sensors.wheel_speed.bias"])
def test_a_relative_factor_on_a_zero_nominal_is_refused(name):
    """The suv's brake delay is 0 and its wheel speeds have no bias: a factor on them varied nothing, silently
    (every variant the nominal car)."""
    u = Uncertainty("suv", (Parameter(name, "uniform", relative=True, min=0.5, max=1.5),))
    with pytest.raises(ConfigError, match=f"'{name}': relative = true, but the car 'suv' has"):
        run_study(Study("suv", u, 4, controllers=("none",), duration_s=1.0), progress=False)
    nonzero = Uncertainty("suv", (Parameter("tire.mu", "uniform", relative=True, min=0.9, max=1.0),))
    check_relative(SUV, reference_sensors(SUV), nonzero)


def test_without_the_relative_check_a_zero_nominal_study_varies_nothing(monkeypatch):
    """The broken variant: with the check off, the study runs and every variant is the nominal car."""
    import rig.studies.monte_carlo as mc
    monkeypatch.setattr(mc, "check_relative", lambda *a: None)
    u = Uncertainty("suv", (Parameter("brake.delay_s", "uniform", relative=True, min=0.5, max=1.5),))
    table = run_study(Study("suv", u, 4, controllers=("none",), duration_s=1.0), progress=False)
    factors = table.column("brake.delay_s/nominal").to_numpy()
    assert len(set(factors.tolist())) == 4  # four different factors drawn ...
    assert {apply(SUV, reference_sensors(SUV), u, np.array([f]))[0].brake.delay_s for f in factors} == {0.0}  # ... one car
