"""The validation report as a paper uses it: figures in PNG, SVG and PDF with named axes, the aligned series as
CSV and Parquet, each channel's noise-floor R, the caveat where a corridor says nothing, the overall verdict
first, and the HTML page rendered in a real browser."""
import json
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

import sim
from runlog_factory import HANDWHEEL_03G_RAD, SENSORS, make_run, perturbed
from validation.analysis import analyse
from validation.config import load_config
from validation.noise_floor import noise_floor
from validation.report import make_report, summary_lines
from validation.rundir import load_source
from validation.scores import corridor_check

CAR = sim.load_preset("scale10")
CONFIG = load_config()


def _no_brake(t_s):
    return np.zeros((t_s.size, 4))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A coasting fishhook (no braking: the wheel speeds stay far from zero) and its report."""
    base = tmp_path_factory.mktemp("paper")
    run = make_run(base / "coast", seed=51, brake_schedule=_no_brake)
    paths = make_report([run], base / "report")
    return run, paths, base / "report"


@pytest.mark.slow
def test_every_figure_is_a_png_an_svg_and_a_pdf_with_named_axes(report):
    _, paths, out = report
    figures = paths["figures"]
    assert {f.kind for f in figures} == {"inputs", "channel"}
    assert len([f for f in figures if f.kind == "channel"]) == len(CONFIG.channels.report)
    for f in figures:
        assert f.png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f.pdf.read_bytes()[:5] == b"%PDF-"
        ET.parse(f.svg)  # well-formed
    svg = {f.channel or f.kind: f.svg.read_text() for f in figures}
    assert "LTR (-)" in svg["ltr_est"] and "roll angle (deg)" in svg["roll_rad"]
    assert "time since the run&#39;s start t = 0 (s)" in svg["roll_rad"] or "time since the run's start" in svg["roll_rad"]
    inputs = svg["inputs"]
    for label in ("road-wheel angle (deg)", "brake torque (N m)", "speed (m/s)", "fl commanded", "fl delivered (model)"):
        assert label in inputs, label
    md = paths["markdown"].read_text()
    for f in figures:  # the Markdown names all three files relative to the report
        assert f"(plots/{f.stem}.png)" in md and f"(plots/{f.stem}.svg)" in md and f"(plots/{f.stem}.pdf)" in md
    assert str(out) not in md


@pytest.mark.slow
def test_the_aligned_series_are_exported_as_csv_and_parquet(report):
    run, paths, out = report
    a = analyse(load_source(run), CONFIG)
    files = paths["series"]
    assert sorted(round(f.rate_hz, 6) for f in files) == [200.0, 1000.0]
    exported = set()
    for f in files:
        parquet, csv = pq.read_table(f.parquet), pacsv.read_csv(f.csv)
        assert parquet.column_names == csv.column_names
        assert parquet.column_names[0] == "time_s"
        for name in f.channels:
            grid, m, s = a.series[name]
            np.testing.assert_array_equal(parquet.column("time_s").to_numpy(), grid)
            np.testing.assert_allclose(parquet.column(f"measured_{name}").to_numpy(), m, rtol=0, atol=1e-12)
            np.testing.assert_allclose(parquet.column(f"simulated_{name}").to_numpy(), s, rtol=0, atol=1e-12)
            np.testing.assert_allclose(csv.column(f"simulated_{name}").to_numpy(), s, rtol=1e-12)
            exported.add(name)
    assert exported == set(CONFIG.channels.report)
    assert "series/run1_1000Hz.parquet" in paths["markdown"].read_text()


@pytest.mark.slow
def test_wheel_speeds_far_from_zero_carry_the_corridor_caveat(report):
    _, paths, _ = report
    doc = json.loads(paths["scores"].read_text())
    scores = doc["runs"][0]["scores"]
    wheels = [n for n in scores if n.startswith("wheel_speed")]
    for name in wheels:
        c = scores[name]["corridor"]
        assert c["meaningless"] and c["outer_over_range"] >= 1.0 and c["caveat"], (name, c)
    for name in ("roll_rad", "ay_mps2", "ltr_est"):
        assert not scores[name]["corridor"]["meaningless"] and scores[name]["corridor"]["caveat"] is None
    md = paths["markdown"].read_text()
    c = scores[wheels[0]]["corridor"]
    assert f"{wheels[0]}: corridor wider than the signal's variation" in md
    assert f"a constant at the measured mean scores R = {c['flat_r']:.3f}" in md


def test_the_corridor_check_tells_an_offset_signal_from_one_about_zero():
    t = np.linspace(0.0, 2.0, 1001)
    wave = np.sin(2 * np.pi * t)
    offset = corridor_check(t, 100.0 + 5.0 * wave)
    about_zero = corridor_check(t, 5.0 * wave)
    one_sided = corridor_check(t, 5.0 * (1 - np.cos(np.pi * t)))  # 0 .. 10, like a J-turn's roll
    assert offset.meaningless and offset.offset_ratio == pytest.approx(10.5, rel=1e-3)
    assert not about_zero.meaningless and about_zero.offset_ratio == pytest.approx(0.5, rel=1e-3)
    assert not one_sided.meaningless and one_sided.offset_ratio == pytest.approx(1.0, rel=1e-3)
    # the flat line at the mean earns the offset signal a "good" grade for nothing; about zero it is poor
    assert offset.flat_r > 0.85 and about_zero.flat_r < 0.4


def _scaled(sensors, k):
    def s(c):
        return replace(c, noise_std=c.noise_std * k)
    return replace(sensors, accel=s(sensors.accel), gyro=s(sensors.gyro), wheel_speed=s(sensors.wheel_speed),
                   steer=s(sensors.steer))


@pytest.mark.slow
def test_the_noise_floor_is_what_a_perfect_model_scores_and_falls_with_the_noise(tmp_path):
    """The car is the model: its R sits at the floor (measured: within 0.006 at the factory's noise and at 4x it,
    a_y 0.874 against a floor of 0.874 at 4x); more sensor noise, a lower floor; none, a floor near 1. A floor
    that drove its car with the noisy measured steering plus a second draw of noise read a_y 0.935 at 4x (the
    car's own response to the noise makes the measured slope noisier, hiding the error), and one that left the
    noise out reads 1 whatever the sensors."""
    floors, scores = {}, {}
    for k in (0.0, 1.0, 4.0):
        run = make_run(tmp_path / f"noise{k:g}", seed=60, sensors=_scaled(SENSORS, k) if k != 1.0 else SENSORS)
        a = analyse(load_source(run), CONFIG)
        floors[k] = noise_floor(a, CONFIG)
        scores[k] = a.scores
    for name in ("ay_mps2", "ltr_est", "roll_rate_radps"):
        f = [floors[k][name].r_mean for k in (0.0, 1.0, 4.0)]
        assert f[0] > f[1] > f[2], (name, f)
        assert f[0] > 0.99 and f[2] < 0.95, (name, f)
    for k in (1.0, 4.0):
        for name in ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps", "ltr_est"):
            assert scores[k][name].iso.overall == pytest.approx(floors[k][name].r_mean, abs=0.015), (name, k)


@pytest.mark.slow
def test_a_failing_multi_run_report_says_fail_first(tmp_path):
    man = sim.fishhook(CAR, 4.39, handwheel_03g_rad=HANDWHEEL_03G_RAD, duration_s=1.5)
    good = make_run(tmp_path / "good", maneuver=man, seed=1)
    bad = make_run(tmp_path / "bad", maneuver=man, seed=2, true_params=perturbed(CAR, roll_stiffness=0.6,
                                                                                  roll_damping=0.5))
    paths = make_report([good, bad], tmp_path / "out")
    doc = json.loads(paths["scores"].read_text())
    lines = summary_lines(doc)
    assert lines[0] == "overall: FAIL: 1 of 2 runs pass"
    md, page = paths["markdown"].read_text(), paths["html"].read_text()
    assert md.index("FAIL") < md.index("PASS")
    assert page.index("FAIL") < page.index("PASS")
    head = md[:md.index("## Run 1")]
    for run in doc["runs"]:  # each key channel's R beside its noise floor in the summary
        for name in doc["key_channels"]:
            assert f"{run['scores'][name]['iso18571']['overall']:.3f}" in md
            assert "noise_floor" in run["scores"][name]
    assert re.search(r"\| \d\.\d{3} \(\d\.\d{3}\) \|", head)  # a key channel's R (its floor)


CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-headless-shell", "chromium-browser",
                                           "google-chrome") if shutil.which(n)), None)
PROBE = """<script>
window.addEventListener("load", () => {
  const imgs = [...document.images];
  const t = document.querySelector("table.summary");
  const out = {images: imgs.length, loaded: imgs.filter(i => i.complete && i.naturalWidth > 0).length,
               widths: imgs.map(i => i.getBoundingClientRect().width),
               content: document.body.clientWidth - parseFloat(getComputedStyle(document.body).paddingLeft)
                        - parseFloat(getComputedStyle(document.body).paddingRight),
               summary_rows: t ? t.tBodies[0].rows.length : -1,
               summary_first: t ? t.tBodies[0].rows[0].cells[1].textContent : "",
               verdict: document.getElementById("verdict").textContent};
  const pre = document.createElement("pre"); pre.id = "probe"; pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>"""


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (apt-get install chromium): the HTML report is "
                                             "rendered in a headless browser only where one is installed")
def test_the_html_report_renders_in_a_headless_browser(report, tmp_path):
    _, paths, _ = report
    page = tmp_path / "probe.html"
    page.write_text(paths["html"].read_text().replace("</body>", PROBE + "</body>"))
    # its own profile: a second chromium on a shared one hands the page to the first and waits for it
    out = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000",
                          f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,900", "--dump-dom",
                          page.as_uri()], capture_output=True, text=True, timeout=300)
    found = re.search(r'<pre id="probe">([^<]*)</pre>', out.stdout)
    assert found, out.stderr[-2000:]
    probe = json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert probe["images"] == len(paths["figures"]) > 0
    assert probe["loaded"] == probe["images"]  # every inlined PNG decoded
    assert all(w == pytest.approx(probe["content"], abs=2) for w in probe["widths"])  # full width
    assert probe["summary_rows"] == 1 and probe["summary_first"].startswith("coast: PASS")
    assert probe["verdict"].startswith("Verdict: PASS: 1 of 1 run pass")
