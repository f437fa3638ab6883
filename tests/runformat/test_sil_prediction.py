"""runformat.sil_prediction: the campaign's SIL prediction written and read by one module; every bad input a
one-line error naming the file, the field, the value and what was expected."""
import dataclasses
import json
import math

import pytest

from runformat.jsonio import JsonError, dumps
from runformat.run import RunFormatError
from runformat.sil_prediction import SCHEMA, SIL_PREDICTION, Peaks, SilPrediction, SilTest, read, write


def _peaks(scale=1.0):
    return Peaks(peak_roll_rad=0.059 * scale, peak_abs_ltr=0.72 * scale, peak_roll_rate_radps=1.01 * scale,
                 speed_lost_mps=1.41 * scale)


def _row(controller="none", speed_kph=50.0, maneuver="fishhook"):
    return SilTest(maneuver=maneuver, speed_kph=speed_kph, controller=controller, car="scale10",
                   speed_mps=4.392052305789416, duration_s=0.6, rate_hz=3162.277660168379,
                   estimate=_peaks(), truth=_peaks(0.99), two_wheel_lift=False)


def _prediction():
    return SilPrediction(model_car="scale10", seed=7,
                         rows=(_row("pid-ltr"), _row("none"), _row("none", maneuver="jturn")))


def _written(tmp_path, edit):
    """A valid file with `edit(doc)` applied to its parsed JSON, written as text."""
    path = tmp_path / SIL_PREDICTION
    doc = _prediction().to_dict()
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


def test_a_prediction_round_trips_through_one_module(tmp_path):
    pred = _prediction()
    path = write(tmp_path / SIL_PREDICTION, pred)
    back = read(path)
    assert back == pred
    assert back.test("fishhook", 50, "pid-ltr").estimate.peak_roll_rad == pytest.approx(0.059)
    assert back.test("fishhook", 50.0, "pid-ltr") is back.rows[0]
    assert back.test("fishhook", 40.0, "pid-ltr") is None


def test_the_file_is_byte_for_byte_the_layout_rig_sil_prediction_1_has_always_had(tmp_path):
    """The layout the campaign wrote as a plain dict before the schema had its module: same keys, same order."""
    row = _row()
    legacy_row = {"maneuver": row.maneuver, "speed_kph": row.speed_kph, "controller": row.controller,
                  "car": row.car, "speed_mps": row.speed_mps, "duration_s": row.duration_s,
                  "rate_hz": row.rate_hz, "estimate": dataclasses.asdict(row.estimate),
                  "truth": dataclasses.asdict(row.truth), "two_wheel_lift": row.two_wheel_lift}
    legacy = {"schema": "rig-sil-prediction/1", "model_car": "scale10", "rows": [legacy_row], "seed": 7}
    path = write(tmp_path / SIL_PREDICTION, SilPrediction(model_car="scale10", rows=(row,), seed=7))
    assert path.read_text() == dumps(legacy)


def test_an_integer_speed_is_kept_as_a_float_so_the_test_matches_its_manifest_entry():
    row = _row(speed_kph=50)
    assert isinstance(row.speed_kph, float) and row.test == ("fishhook", 50.0, "none")


def _one_line(exc_info, *parts):
    text = str(exc_info.value)
    assert "\n" not in text
    for part in parts:
        assert part in text, (part, text)


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(RunFormatError) as exc:
        read(tmp_path / SIL_PREDICTION)
    _one_line(exc, str(tmp_path / SIL_PREDICTION), "no SIL prediction", SCHEMA)


@pytest.mark.parametrize("text", ['{"schema": "rig-sil-prediction/1", "rows": [', "", '{"seed": NaN}'])
def test_a_truncated_or_invalid_file_is_named(tmp_path, text):
    path = tmp_path / SIL_PREDICTION
    path.write_text(text)
    with pytest.raises(JsonError) as exc:
        read(path)
    _one_line(exc, str(path), "not strict JSON")


def test_a_wrong_schema_is_named_with_the_expected_one(tmp_path):
    path = _written(tmp_path, lambda d: d.update(schema="rig-sil-prediction/9"))
    with pytest.raises(RunFormatError) as exc:
        read(path)
    _one_line(exc, str(path), "schema: 'rig-sil-prediction/9'", f"expected {SCHEMA!r}")


def test_a_document_that_is_not_an_object_is_refused(tmp_path):
    path = tmp_path / SIL_PREDICTION
    path.write_text("[1, 2]")
    with pytest.raises(RunFormatError) as exc:
        read(path)
    _one_line(exc, str(path), SCHEMA)


@pytest.mark.parametrize("edit, field, expected", [
    (lambda d: d["rows"][1]["estimate"].pop("peak_abs_ltr"), "rows[1].estimate.peak_abs_ltr: missing",
     "a finite number"),
    (lambda d: d["rows"][0].pop("controller"), "rows[0].controller: missing", "a non-empty string"),
    (lambda d: d.pop("seed"), "seed: missing", "an integer"),
    (lambda d: d.pop("rows"), "rows: missing", "a list of tests"),
])
def test_a_missing_field_is_named_with_what_was_expected(tmp_path, edit, field, expected):
    path = _written(tmp_path, edit)
    with pytest.raises(RunFormatError) as exc:
        read(path)
    _one_line(exc, str(path), field, f"expected {expected}")


@pytest.mark.parametrize("edit, field, expected", [
    (lambda d: d["rows"][2]["truth"].update(peak_roll_rad=None), "rows[2].truth.peak_roll_rad: null",
     "a finite number"),
    (lambda d: d["rows"][0]["estimate"].update(speed_lost_mps="1.4"), "rows[0].estimate.speed_lost_mps: '1.4'",
     "a finite number"),
    (lambda d: d["rows"][0].update(rate_hz=0), "rows[0].rate_hz: 0.0", "a finite number > 0"),
    (lambda d: d["rows"][0].update(speed_kph=True), "rows[0].speed_kph: True", "a finite number > 0"),
    (lambda d: d["rows"][0].update(two_wheel_lift=1), "rows[0].two_wheel_lift: 1", "true or false"),
    (lambda d: d.update(seed=7.5), "seed: 7.5", "an integer"),
    (lambda d: d.update(model_car=""), "model_car: ''", "a non-empty string"),
    (lambda d: d["rows"][0].update(estimate=[1, 2]), "rows[0].estimate: [1, 2]", "an object with"),
    (lambda d: d["rows"][0].update(extra=1), "rows[0].extra: unknown field", "expected only maneuver"),
])
def test_a_bad_or_non_finite_value_is_named_with_the_value_and_what_was_expected(tmp_path, edit, field, expected):
    path = _written(tmp_path, edit)
    with pytest.raises(RunFormatError) as exc:
        read(path)
    _one_line(exc, str(path), field, expected)


def test_a_non_finite_figure_is_refused_when_written_not_turned_into_a_null_the_reader_refuses():
    with pytest.raises(RunFormatError) as exc:
        Peaks(peak_roll_rad=math.nan, peak_abs_ltr=0.7, peak_roll_rate_radps=1.0, speed_lost_mps=1.0)
    _one_line(exc, "peak_roll_rad: nan", "expected a finite number")


def test_a_test_twice_is_refused_naming_both_rows(tmp_path):
    path = _written(tmp_path, lambda d: d["rows"].append(dict(d["rows"][0])))
    with pytest.raises(RunFormatError) as exc:
        read(path)
    _one_line(exc, str(path), "rows[3]: test fishhook at 50 km/h with pid-ltr again (rows[0])", "each test once")


def test_without_the_once_per_test_rule_the_report_would_silently_take_the_first_of_two_predictions(tmp_path):
    """The broken variant the rule guards against: a reader that keeps every row answers a test with
    whichever row it meets first, so a second, different prediction of the same test goes unseen."""
    first, second = _row("none"), dataclasses.replace(_row("none"), estimate=_peaks(2.0))
    broken = object.__new__(SilPrediction)  # skips __post_init__, i.e. the rule
    object.__setattr__(broken, "rows", (first, second))
    assert broken.test("fishhook", 50.0, "none") is first  # the second prediction is lost without a word
    with pytest.raises(RunFormatError, match="again"):
        SilPrediction(model_car="scale10", rows=(first, second), seed=7)


def test_the_campaign_report_s_metrics_are_the_predictions_peaks():
    from validation.campaign_report import METRICS
    assert tuple(METRICS) == tuple(f.name for f in dataclasses.fields(Peaks))
