"""What software wrote a file: the project's version, its source revision, and every dependency's version.

    prov = provenance()                 # cached per process
    doc["provenance"] = prov.as_dict()  # {"project": ..., "version": ..., "source": {"commit": ..., "dirty": ...}, ...}

The version and the declared dependencies come from the pyproject.toml of the checkout this package
runs from (the source actually running), else from the installed distribution's metadata. The source
revision is the git commit and whether tracked files differ from it, when the package runs from a git
checkout (a worktree counts) and git is on the PATH; None otherwise (an installed wheel, a tarball).
Each dependency, core and optional, gets its installed version, None where it is not installed.
Standard library only, so the rig's run.json writer can call it too: run.json's "provenance" is as_dict() at
the start of the run (read back typed with Provenance.from_dict).
"""
from __future__ import annotations

from typing import Any

import functools
import importlib.metadata as metadata
import platform
import re
import subprocess
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

DISTRIBUTION = "rollover-hil-rig"
ROOT = Path(__file__).resolve().parent.parent  # the checkout holding runformat/ (and pyproject.toml)
_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")


@dataclass(frozen=True)
class SourceRevision:
    """The git commit the code runs from, and whether tracked files differ from it."""

    commit: str
    dirty: bool


@dataclass(frozen=True)
class Provenance:
    project: str
    version: str | None
    source: SourceRevision | None  # None: not run from a git checkout (or git missing)
    python: str
    dependencies: dict[str, str | None] = field(default_factory=dict)  # declared name -> installed version

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, doc: Any) -> Provenance:
        """Back from as_dict() (run.json's "provenance"); ValueError naming the key that is wrong."""
        if not isinstance(doc, dict):
            raise ValueError(f"expected an object, got {doc!r}")
        unknown = sorted(set(doc) - {"project", "version", "source", "python", "dependencies"})
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; expected project, version, source, python, dependencies")
        for key, optional in (("project", False), ("version", True), ("python", False)):
            value = doc.get(key)
            if not (isinstance(value, str) or (optional and value is None)):
                raise ValueError(f"{key}: expected a string{' or null' if optional else ''}, got {value!r}")
        src = doc.get("source")
        if src is not None and not (isinstance(src, dict) and set(src) == {"commit", "dirty"}
                                    and isinstance(src["commit"], str) and isinstance(src["dirty"], bool)):
            raise ValueError(f"source: expected null or {{commit: string, dirty: true/false}}, got {src!r}")
        deps = doc.get("dependencies", {})
        if not (isinstance(deps, dict) and all(isinstance(k, str) and (v is None or isinstance(v, str))
                                               for k, v in deps.items())):
            raise ValueError(f"dependencies: expected an object of name -> version string or null, got {deps!r}")
        return cls(doc["project"], doc.get("version"), SourceRevision(src["commit"], src["dirty"]) if src else None,
                   doc["python"], dict(deps))


def _requirement_name(spec: str) -> str | None:
    m = _NAME.match(spec)
    return m.group(1) if m else None


def _declared(root: Path) -> tuple[str, str | None, list[str]]:
    """(project name, version, requirement strings) from root/pyproject.toml, else the installed metadata."""
    pyproject = root / "pyproject.toml"
    if pyproject.is_file():
        try:
            project = tomllib.loads(pyproject.read_text(encoding="utf-8")).get("project", {})
        except (OSError, tomllib.TOMLDecodeError):
            project = {}
        if project.get("name"):
            reqs = list(project.get("dependencies", []))
            for extra in project.get("optional-dependencies", {}).values():
                reqs += list(extra)
            return str(project["name"]), project.get("version"), reqs
    try:
        return DISTRIBUTION, metadata.version(DISTRIBUTION), list(metadata.requires(DISTRIBUTION) or [])
    except metadata.PackageNotFoundError:
        return DISTRIBUTION, None, []


def _installed(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _git(root: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def source_revision(root: Path = ROOT) -> SourceRevision | None:
    """The git commit of the checkout at root and its dirty flag (tracked files only); None without git."""
    if not (root / ".git").exists():
        return None
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    if commit is None or status is None:
        return None
    return SourceRevision(commit.strip(), bool(status.strip()))


@functools.lru_cache(maxsize=4)
def provenance(root: Path = ROOT) -> Provenance:
    """The provenance of the software running now (see the module docstring); computed once per process."""
    name, version, reqs = _declared(root)
    deps: dict[str, str | None] = {}
    for spec in reqs:
        dep = _requirement_name(spec)
        if dep and dep not in deps:
            deps[dep] = _installed(dep)
    return Provenance(name, version, source_revision(root), platform.python_version(), deps)


def describe(doc: dict[str, Any]) -> str:
    """One line for a report from Provenance.as_dict(): version, commit (dirty or not), Python."""
    src = doc.get("source")
    rev = (f"git {src['commit'][:12]}{' with uncommitted changes' if src['dirty'] else ''}" if src
           else "not from a git checkout")
    return (f"{doc['project']} {doc['version'] or '(version unknown)'}, {rev}, Python {doc['python']}; "
            f"{len(doc['dependencies'])} dependencies' versions recorded")
