"""runformat.provenance: the version, source revision and dependency versions that validation records."""
import json
import shutil
import subprocess

import numpy as np
import pytest

from runformat.provenance import ROOT, describe, provenance, source_revision

PYPROJECT = '[project]\nname = "demo-project"\nversion = "1.2.3"\ndependencies = ["numpy>=1", "no-such-package-xyz"]\n' \
            '[project.optional-dependencies]\ntest = ["pytest>=8; python_version > \'3\'"]\n'


def _git(cwd, *args):
    subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                   env={"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t", "PATH": "/usr/bin:/bin", "HOME": str(cwd)})


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_a_git_checkout_gives_its_commit_and_dirty_flag(tmp_path):
    (tmp_path / "pyproject.toml").write_text(PYPROJECT)
    assert provenance.__wrapped__(tmp_path).source is None  # no checkout: no revision
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", "pyproject.toml")
    _git(tmp_path, "commit", "-q", "-m", "x")
    clean = provenance.__wrapped__(tmp_path)
    assert len(clean.source.commit) == 40 and not clean.source.dirty
    (tmp_path / "untracked.txt").write_text("not part of the source")
    assert not source_revision(tmp_path).dirty
    (tmp_path / "pyproject.toml").write_text(PYPROJECT + "# edited\n")
    assert source_revision(tmp_path).dirty
    assert clean.project == "demo-project" and clean.version == "1.2.3"
    assert clean.dependencies["numpy"] == np.__version__
    assert clean.dependencies["no-such-package-xyz"] is None
    assert clean.dependencies["pytest"] == pytest.__version__  # optional extras too
    assert "git " in describe(clean.as_dict()) and "uncommitted" not in describe(clean.as_dict())


@pytest.mark.slow
def test_the_running_checkout_and_what_validation_writes(tmp_path):
    from runlog_factory import make_run
    from validation.report import make_report
    prov = provenance()
    assert prov.project == "rollover-hil-rig" and prov.version
    assert {"numpy", "scipy", "python-can", "cantools"} <= set(prov.dependencies)
    assert all(v for k, v in prov.dependencies.items() if k in ("numpy", "scipy", "python-can", "cantools"))
    if (ROOT / ".git").exists() and shutil.which("git"):
        assert prov.source is not None and len(prov.source.commit) == 40
    run = make_run(tmp_path / "run", seed=2)
    paths = make_report([run], tmp_path / "report")
    doc = json.loads(paths["scores"].read_text())
    assert doc["provenance"] == json.loads(json.dumps(prov.as_dict()))
    assert "Software: rollover-hil-rig" in paths["markdown"].read_text()
