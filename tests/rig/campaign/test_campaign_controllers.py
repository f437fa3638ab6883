"""Plain-Python controllers in a campaign plan: named as `rig run --controller` names them (FILE.py:Class relative to
the plan, package.module:Class, a [controller.NAME] table with its settings), each run built by the builder `rig run`
uses, and their source (file, SHA-256, settings) in manifest.json, each run's run.json and the report. One short run
on the emulated car; the rest without a car."""
import json
import shutil
from pathlib import Path

import pytest

from rig.campaign import campaign as camp
from rig.cli import main
from rig.control.loading import LoadedController
from runformat.campaign import read_manifest
from runformat.run import read_run
from runformat.sil_prediction import read as read_sil_prediction
from rollover.settings import ConfigError
from repo_paths import REPO

EXAMPLE = REPO / "examples" / "controllers" / "pid_ltr.py"
HEAD = """name = "user"
car = "scale10"
maneuvers = ["jturn"]
speeds_kph = [40.0]
speed_basis = "full-scale"
repeats = 1
seed = 3
"""


def _plan(tmp_path, body: str, name="plan.toml") -> Path:
    (tmp_path / "ctl").mkdir(exist_ok=True)
    shutil.copy(EXAMPLE, tmp_path / "ctl" / "pid_ltr.py")
    path = tmp_path / name
    path.write_text(HEAD + body)
    return path


def test_plan_controllers_are_named_like_rig_runs_with_settings_from_a_table_or_a_file(tmp_path):
    (tmp_path / "soft.toml").write_text("threshold = 0.6\n")
    path = _plan(tmp_path, 'controllers = ["none", "ctl/pid_ltr.py:PidLtr", "soft", "firm"]\n'
                           '[controller.soft]\nspec = "ctl/pid_ltr.py:PidLtr"\nconfig = "soft.toml"\n'
                           '[controller.firm]\nspec = "ctl/pid_ltr.py:PidLtr"\nsettings = { threshold = 0.3 }\n')
    loaded = camp.load_plan(path)
    assert loaded.plan.controllers == ("none", "py-pid-ltr", "soft", "firm")  # a bare spec: its class's name
    assert {e.controller for e in camp.planned_runs(loaded.plan)} == set(loaded.plan.controllers)
    sources = loaded.sources()
    assert sources["soft"]["settings"] == {"threshold": 0.6} and sources["firm"]["settings"] == {"threshold": 0.3}
    assert sources["soft"]["origin"] == sources["py-pid-ltr"]["origin"]
    assert Path(sources["soft"]["origin"]).resolve() == (tmp_path / "ctl" / "pid_ltr.py").resolve()
    assert len(sources["soft"]["sha256"]) == 64 and sources["none"]["kind"] == "builtin"
    spec = camp.run_spec(loaded, camp.Entry("x", "jturn", 40.0, "firm", 1), tmp_path / "c")
    assert isinstance(spec.controller, LoadedController) and spec.controller.name == "firm"
    assert spec.controller.build(spec.car).threshold == 0.3
    assert camp.run_spec(loaded, camp.Entry("x", "jturn", 40.0, "none", 1), tmp_path / "c").controller == "none"


@pytest.mark.parametrize("body, message", [
    ('controllers = ["pid"]\n', "controllers: expected each one of none, pid-ltr, pid-roll, fuzzy, got 'pid'"),
    ('controllers = ["a"]\n[controller.a]\nspec = "ctl/nope.py:PidLtr"\n', r"\[controller.a\]: .*nope.py: no such file"),
    ('controllers = ["a"]\n[controller.a]\nspec = "ctl/pid_ltr.py:PidLtr"\ngains = 1\n', "unknown key gains"),
    ('controllers = ["a"]\n[controller.a]\nspec = "ctl/pid_ltr.py:PidLtr"\nconfig = "no.toml"\n',
     "config 'no.toml': no such file"),
    ('controllers = ["soft"]\n[controller.soft]\nspec = "pid-ltr"\n', "spec 'pid-ltr' is a built-in law"),
    ('controllers = ["none"]\n[controller.a]\nspec = "ctl/pid_ltr.py:PidLtr"\n', r"\[controller.a\] is not in"),
    ('controllers = ["ctl/pid_ltr.py:PidLtr", "a"]\n[controller.a]\nspec = "ctl/pid_ltr.py:PidLtr"\n'
     'settings = {}\n[controller.py-pid-ltr]\nspec = "x"\n', "is not in controllers"),
    ('controllers = ["a", "b"]\n[controller.a]\nspec = "ctl/pid_ltr.py:PidLtr"\n'
     '[controller.b]\nspec = "ctl/pid_ltr.py:PidLtr"\nsettings = 3\n', "settings must be a table"),
    ('controllers = ["ctl/pid_ltr.py:PidLtr", "py-pid-ltr"]\n[controller.py-pid-ltr]\nspec = "ctl/pid_ltr.py:PidLtr"\n',
     "two controllers are named 'py-pid-ltr'"),
])
def test_a_bad_plan_controller_is_refused_in_one_line_naming_the_plan(tmp_path, body, message):
    path = _plan(tmp_path, body)
    with pytest.raises(ConfigError, match=message) as err:
        camp.load_plan(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_resumed_campaign_refuses_a_controller_whose_source_changed(tmp_path):
    path = _plan(tmp_path, 'controllers = ["ctl/pid_ltr.py:PidLtr"]\n')
    camp.open_campaign(camp.load_plan(path), tmp_path / "c")
    assert camp.open_campaign(camp.load_plan(path), tmp_path / "c")  # unchanged: resumes
    src = tmp_path / "ctl" / "pid_ltr.py"
    src.write_text(src.read_text() + "\n# tuned\n")
    with pytest.raises(camp.CampaignError, match="controller py-pid-ltr's source changed since the campaign began"):
        camp.open_campaign(camp.load_plan(path), tmp_path / "c")


@pytest.mark.hil
def test_a_user_controller_campaign_on_the_emulated_car_names_its_source_everywhere(tmp_path, capsys):
    path = _plan(tmp_path, 'controllers = ["soft"]\nemulate_car = "scale10_asbuilt"\nrate_scale = 0.25\n'
                           'duration_s = 0.6\nrequire_timing_budget = false\ncheck_window_s = 0.1\n'
                           '[controller.soft]\nspec = "ctl/pid_ltr.py:PidLtr"\nsettings = { threshold = 0.45 }\n')
    out = tmp_path / "out"
    assert main(["campaign", str(path), "--out", str(out), "--no-validation"]) == 0, capsys.readouterr()
    manifest = read_manifest(out)
    entry = next(iter(manifest.entries.values()))
    assert entry.status == "done" and entry.controller == "soft"
    source = manifest.plan["controller_sources"]["soft"]
    run = read_run(out / entry.run_dir)
    assert run.controller == "soft"
    assert run.settings["controller_source"] == source and source["settings"] == {"threshold": 0.45}
    report = json.loads((out / "report" / "campaign_report.json").read_text())
    assert report["controllers"]["soft"]["sha256"] == source["sha256"]
    assert "## Controllers" in (out / "report" / "report.md").read_text()
    sil = read_sil_prediction(out / "sil_prediction.json")
    assert [r.controller for r in sil.rows] == ["soft"]


def test_the_shipped_user_controller_plan_loads_its_controllers():
    loaded = camp.load_plan(REPO / "campaigns" / "user-controller.toml")
    assert loaded.plan.controllers == ("none", "pid-ltr", "py-pid", "py-pid-early")
    sources = loaded.sources()
    assert sources["py-pid"]["sha256"] == sources["py-pid-early"]["sha256"]
    assert sources["py-pid-early"]["settings"] == {"threshold": 0.4} and sources["py-pid"]["settings"] == {}


def test_a_plan_named_controller_keeps_its_name_when_pickled_to_a_worker(tmp_path):
    import pickle
    path = _plan(tmp_path, 'controllers = ["soft"]\n[controller.soft]\nspec = "ctl/pid_ltr.py:PidLtr"\n'
                           'settings = { threshold = 0.45 }\n')
    loaded = camp.load_plan(path).controller("soft")
    again = pickle.loads(pickle.dumps(loaded))
    assert again.name == "soft" and again.source == loaded.source
