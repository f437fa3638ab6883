"""The numba cache directory is keyed by the project's sources (rollover/numba_cache.py).

numba checks only each cached function's own file, so an edit to a kernel another module inlines would run
stale machine code from an unkeyed cache; these tests show the key follows every source edit and that a
NUMBA_CACHE_DIR the user chose is left alone.
"""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rollover import numba_cache
from repo_paths import REPO

ROOT = REPO


def _copy_tree(tmp_path: Path) -> Path:
    copy = tmp_path / "src"
    for package in numba_cache.PACKAGES:
        shutil.copytree(ROOT / package, copy / package, ignore=shutil.ignore_patterns("__pycache__"))
    return copy


def test_key_changes_when_an_inlined_kernel_module_changes(tmp_path):
    copy = _copy_tree(tmp_path)
    before = numba_cache.source_key(copy)
    assert numba_cache.source_key(copy) == before          # deterministic
    assert before == numba_cache.source_key(ROOT)          # the copy has the same sources
    estimation = copy / "rig" / "control" / "estimation.py"
    estimation.write_text(estimation.read_text() + "\n# an edit\n")
    edited = numba_cache.source_key(copy)
    assert edited != before
    (copy / "sim" / "extra_kernel.py").write_text("X = 1\n")   # a new module changes it too
    assert numba_cache.source_key(copy) not in {before, edited}
    cache_root = tmp_path / "cache"
    assert numba_cache.keyed_cache_dir(copy, cache_root) == cache_root / f"numba-{numba_cache.source_key(copy)}"


def _numba_cache_dir_in_child(env_updates: dict[str, str | None], numba_first: bool) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    for name, value in env_updates.items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    env["PYTHONPATH"] = str(ROOT)
    code = ("import numba\n" if numba_first else "") + (
        "import rollover.numba_cache\nfrom numba.core import config\nprint(config.CACHE_DIR)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


@pytest.mark.slow
def test_explicit_numba_cache_dir_is_respected(tmp_path):
    chosen = str(tmp_path / "mine")
    for numba_first in (False, True):
        assert _numba_cache_dir_in_child({"NUMBA_CACHE_DIR": chosen}, numba_first) == chosen


@pytest.mark.slow
def test_unset_numba_cache_dir_gets_the_keyed_directory_even_if_numba_loaded_first(tmp_path):
    expected = str(tmp_path / "xdg" / numba_cache.APP_NAME / f"numba-{numba_cache.source_key(ROOT)}")
    for numba_first in (False, True):
        got = _numba_cache_dir_in_child({"NUMBA_CACHE_DIR": None, "XDG_CACHE_HOME": str(tmp_path / "xdg")},
                                        numba_first)
        assert got == expected
    assert Path(expected).is_dir()
