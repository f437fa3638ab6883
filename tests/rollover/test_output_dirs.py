"""Every output-taking subcommand refuses, before any work, an output directory the system will not make.

One table: each subcommand that writes a directory or file x each way an output path fails with an OSError
other than EACCES (a path through a regular file: ENOTDIR; a component too long: ENAMETOOLONG, also under a
directory that does not exist yet, which stat alone does not reveal; a pseudo file system that refuses new
directories even to root: /proc, /sys). Each must end with exit 2, one line on stderr naming the path and
what was expected, and nothing written. The checks are rollover.outdir.check_output_dir, which makes the
directory and a probe file for real (root ignores permission bits, /proc answers access() with yes).
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from rig.cli import EXIT_INPUT, main
from rollover.errors import InputError
from rollover.outdir import check_output_dir
from runlog_factory import make_run
from repo_paths import REPO

COMMANDS = {  # subcommand -> argv with {out} for the output directory (or {out}/x.toml for a file)
    "sim": ["sim", "--out", "{out}"],
    "sil": ["sil", "--out", "{out}"],
    "sil --compare": ["sil", "--compare", "--out", "{out}"],
    "tune": ["tune", "--out", "{out}/x.toml"],
    "identify": ["identify", "{run}", "--out", "{out}/x.toml"],
    "report": ["report", "{run}", "--out", "{out}"],
    "run": ["run", "--runs-dir", "{out}"],
    "demo": ["demo", "--runs-dir", "{out}"],
    "campaign": ["campaign", "{plan}", "--out", "{out}"],
}
KINDS = {  # how the output path fails -> (path template, a word the message must contain)
    "through a file": ("{file}/sub", "is a file"),
    "name too long": ("{root}/" + "a" * 300, "too long"),
    "too long under a missing dir": ("{root}/missing/" + "b" * 300 + "/c", "too long"),
    "in /proc": ("/proc/rollover-out-check/x", "/proc"),
    "in /sys": ("/sys/rollover-out-check", "/sys"),
}
PLAN = REPO / "campaigns" / "seed-study.toml"


@pytest.fixture(scope="module")
def valid_run(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("valid") / "run")


def _listing(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("command", list(COMMANDS))
def test_an_output_path_the_system_refuses_is_one_line_before_any_work(command, kind, tmp_path, monkeypatch,
                                                                        capsys, valid_run):
    root = tmp_path / "cwd"
    root.mkdir()
    (root / "file").write_text("x")
    monkeypatch.chdir(root)
    template, word = KINDS[kind]
    out = template.format(file=root / "file", root=root)
    argv = [a.format(out=out, run=valid_run, plan=PLAN) for a in COMMANDS[command]]
    before = _listing(root)
    assert main(argv) == EXIT_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0] and "expected" in err[0] and word in err[0], err[0]
    assert _listing(root) == before                       # nothing written, no directory left behind
    assert not Path("/proc/rollover-out-check").exists() and not Path("/sys/rollover-out-check").exists()


def test_the_check_leaves_nothing_unless_asked_and_keeps_what_existed(tmp_path):
    target = tmp_path / "a" / "b" / "c"
    assert check_output_dir(target) == target and not (tmp_path / "a").exists()
    assert check_output_dir(target, create=True) == target and target.is_dir()
    assert os.listdir(target) == []                       # the probe file is gone
    (tmp_path / "f").write_text("")
    with pytest.raises(InputError, match=r"^the campaign directory .*: expected a directory .* is a file$"):
        check_output_dir(tmp_path / "f" / "x", "the campaign directory")
