"""Field campaigns: a study's plan, its seeded run order, the manifest that makes it resumable, the
pre-run check and the loop over the runs.

    plan = load_plan("campaigns/seed-study.toml")      # frozen, validated (rollover.settings), errors name the key
    manifest = open_campaign(plan, campaign_dir)        # new, or the existing one (same plan) to resume
    result = run_campaign(manifest, campaign_dir, execute=..., check=..., prompt=...)

A plan lists the rig's model car, maneuvers, full-scale-equivalent (Froude) speeds, controllers, repeats
and a seed; the runs (every maneuver x speed x controller x repeat) are shuffled with the seed, so slow
drift (battery, tyre wear, temperature) spreads over the controllers instead of masquerading as their
effect. The manifest (runformat.campaign) is rewritten atomically before and after every run: a crash,
a Ctrl-C or a failed run never loses a run already done, and running the same command again attempts
the runs not done yet, in order, so each planned run ends done exactly once.

Before each run: the pre-run check (car state, battery, bus health from a short listen on the bus;
the last run's outcome) and, on a real car, the operator's prompt ("reposition, press Enter; s skips,
q stops"). How a run is executed is the caller's (`execute`): the CLI builds each run with `run_spec`
(rig.hil.runspec.build_run_spec, the builder `rig run` uses) and calls rig.hil.harness; tests inject their own.

Controllers are named as everywhere else (`plan_controllers`): a built-in law, FILE.py:Class relative to the
plan, package.module:Class, an installed controller, or a [controller.NAME] table with its spec and settings
(`config = "FILE.toml"` or a `settings` table). manifest.json's plan records each one's source (module or
file path relative to the working directory, SHA-256 of its source file, settings), each run's run.json
its controller_source, and the report lists them; a campaign whose controller source or settings changed
since it began is refused on resume.
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import logging
import os
import random
import re
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can

from firmware_proto.codec import CarState, Codec, FrameError
from rig.control.laws import LAW_NAMES
from rig.control.loading import LoadedController, installed_controllers, load_controller, read_settings
from runformat import sha256_text
from runformat.campaign import Attempt, Entry, Manifest, manifest_path, read_manifest, write_manifest  # noqa: F401
from runformat.sil_prediction import SIL_PREDICTION, Peaks, SilPrediction, SilTest, write as write_sil_prediction
from rollover.errors import InputError
from rollover.settings import ConfigError, from_mapping, require
from rollover.outdir import make_output_dir
from sim import catalog as sim_maneuvers

log = logging.getLogger(__name__)

MANEUVERS = sim_maneuvers.NAMES  # or a FILE.csv steering profile (sim_maneuvers.check)


class CampaignError(ConfigError):
    """A campaign that cannot start or go on (a plan changed under its manifest, a bad directory)."""


def _unique(values: tuple, what: str) -> None:
    require(len(values) > 0, what, "a non-empty list", list(values))
    require(len(set(values)) == len(values), what, "no value twice", list(values))


@dataclass(frozen=True)
class CampaignPlan:
    """A study: every maneuver x speed x controller, `repeats` times, in an order shuffled with `seed`."""

    name: str = field(metadata={"doc": "the campaign's name"})
    car: str = field(metadata={"doc": "the rig's model car: preset or car TOML"})
    maneuvers: tuple[str, ...] = field(metadata={"doc": f"list of {', '.join(MANEUVERS)}"})
    speeds_kph: tuple[float, ...] = field(metadata={"doc": "entry speeds in km/h (see speed_basis)"})
    controllers: tuple[str, ...] = field(metadata={"doc": f"list of {', '.join(LAW_NAMES)}, the NAME of a "
                                                          "[controller.NAME] table, FILE.py:Class (relative to the "
                                                          "plan), package.module:Class or an installed controller"})
    repeats: int = field(metadata={"doc": "runs of each test"})
    seed: int = field(metadata={"doc": "seed of the run order"})
    speed_basis: str = "auto"  # as `rig run --speed-basis`: auto, car, full-scale (Froude)
    direction: str = "left"
    duration_s: float | None = None  # maneuver length (default: the maneuver's own)
    emulate_car: str | None = None  # the emulated car's parameter set: an emulated campaign; absent: a real car
    bus: str | None = None  # INTERFACE:CHANNEL (default: the rig config's [bus], else virtual:rig)
    config: str | None = None  # a `rig run --config` TOML ([bus], [loop], [session]), relative to the plan
    rate_scale: float | None = None
    rate_hz: float | None = None
    require_timing_budget: bool = True  # a run that broke the loop's timing budget is failed, to be run again
    min_battery_V: float | None = None  # pre-run check and arming; a run that starts below it is not done
    check_window_s: float = 0.3  # how long the pre-run check listens to the bus (x 1 / rate scale)

    def __post_init__(self) -> None:
        require(bool(self.name.strip()) and "/" not in self.name, "name", "a non-empty name without '/'", self.name)
        _unique(self.maneuvers, "maneuvers")
        for m in self.maneuvers:
            require(m in MANEUVERS or sim_maneuvers.is_csv(m), "maneuvers",
                    f"each one of {', '.join(MANEUVERS)} or a FILE.csv", m)
        _unique(self.speeds_kph, "speeds_kph")
        for s in self.speeds_kph:
            require(0 < s <= 200, "speeds_kph", "each in (0, 200] km/h", s)
        _unique(self.controllers, "controllers")  # each resolved by load_plan (a law, a table, a spec)
        require(1 <= self.repeats <= 100, "repeats", "an integer 1..100", self.repeats)
        require(self.speed_basis in ("auto", "car", "full-scale"), "speed_basis", "auto, car or full-scale",
                self.speed_basis)
        require(self.direction in ("left", "right"), "direction", "left or right", self.direction)
        require(self.duration_s is None or 0 < self.duration_s <= 60, "duration_s", "a number in (0, 60] s",
                self.duration_s)
        require(self.rate_scale is None or 0 < self.rate_scale <= 1, "rate_scale", "a number in (0, 1]",
                self.rate_scale)
        require(self.rate_hz is None or 10 <= self.rate_hz <= 5000, "rate_hz", "a number in [10, 5000] Hz",
                self.rate_hz)
        require(self.min_battery_V is None or 3.0 <= self.min_battery_V <= 20.0, "min_battery_V",
                "a number in [3, 20] V (a 1S pack's 3.0 V floor to a 4S pack's 16.8 V full)", self.min_battery_V)
        require(0.05 <= self.check_window_s <= 10, "check_window_s", "a number in [0.05, 10] s", self.check_window_s)

    @property
    def emulated(self) -> bool:
        return self.emulate_car is not None

    def as_table(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if v is not None}


@dataclass(frozen=True)
class LoadedPlan:
    """A plan and where it came from (its text's hash identifies it in the manifest), with its controllers
    loaded: `controllers` maps each name in plan.controllers to its LoadedController (rig.control.loading)."""

    plan: CampaignPlan
    path: Path
    sha256: str
    controllers: dict = field(default_factory=dict)

    def config_path(self) -> Path | None:
        """The plan's `config` file, relative to the plan's directory."""
        return None if self.plan.config is None else (self.path.parent / self.plan.config)

    def controller(self, name: str) -> LoadedController:
        """The plan's controller of that name (a built-in law without settings when the plan has none)."""
        return self.controllers.get(name) or load_controller(name)

    def sources(self) -> dict[str, dict]:
        """Each controller's source (name, spec, kind, origin, SHA-256 of its source, settings): manifest.json's
        plan.controller_sources, which the campaign report shows."""
        return {name: self.controller(name).source.as_dict() for name in self.plan.controllers}

    def table(self) -> dict:
        """The plan as manifest.json records it."""
        return {**self.plan.as_table(), "controller_sources": self.sources()}


def load_plan(path: str | Path, **overrides) -> LoadedPlan:
    """The plan in a TOML file, validated, its controllers loaded; `overrides` (e.g. emulate_car=...) replace keys
    before validation. ConfigError names the file, the key, the value and what was expected."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"campaign plan {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read campaign plan {path}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    data.update({k: v for k, v in overrides.items() if v is not None})
    tables = data.pop("controller", {})
    plan = from_mapping(CampaignPlan, data, str(path))
    controllers = plan_controllers(plan.controllers, tables, path)
    plan = dataclasses.replace(plan, controllers=tuple(controllers))
    # the hash covers the plan as it is run (the file's text and any command-line overrides)
    digest = sha256_text(text + "".join(f"\n#override {k}={v!r}" for k, v in sorted(overrides.items())
                                        if v is not None))
    return LoadedPlan(plan, path, digest, controllers)


# ---- the plan's controllers -------------------------------------------------------------------------

CONTROLLER_KEYS = ("spec", "config", "settings")
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


def plan_controllers(names: tuple[str, ...], tables, path: Path) -> dict[str, LoadedController]:
    """The plan's controllers by the name its runs, run.json and the report give them.

    Each entry of `controllers` is a built-in law (none, pid-ltr, pid-roll, fuzzy), the NAME of a
    `[controller.NAME]` table, or a spec as `rig run --controller` takes it (FILE.py:Class relative to the
    plan's directory, package.module:Class, an installed controller's name; named by its class's `name`).
    A table holds `spec` and the settings: `config = "FILE.toml"` (relative to the plan) or a `settings`
    table; a built-in law's table is named by the law and its settings are a rig controller file's."""
    where = f"{path}: "
    if not isinstance(tables, dict) or not all(isinstance(t, dict) for t in tables.values()):
        raise ConfigError(f"{where}controller must be tables [controller.NAME] (spec, config or settings), got "
                          f"{tables!r}")
    unused = sorted(set(tables) - set(names))
    if unused:
        raise ConfigError(f"{where}[controller.{unused[0]}] is not in controllers {list(names)}; expected each "
                          "[controller.NAME] table's NAME listed there")
    out: dict[str, LoadedController] = {}
    for entry in names:
        table = tables.get(entry)
        if table is not None:
            loaded = _table_controller(entry, table, path)
        elif entry in LAW_NAMES:
            loaded = load_controller(entry)
        elif ":" in entry or entry in installed_controllers():
            loaded = _load(entry, {}, path, f"controllers: {entry!r}")
        else:
            raise ConfigError(f"{where}controllers: expected each one of {', '.join(LAW_NAMES)}, got {entry!r}; or the "
                              "NAME of a [controller.NAME] table, FILE.py:Class (relative to the plan), "
                              "package.module:Class or an installed controller")
        name = loaded.name
        if loaded.builtin is None and name in LAW_NAMES:
            raise ConfigError(f"{where}controllers: {entry!r} calls itself {name!r}, the name of a built-in law; "
                              "expected another name (a [controller.NAME] table names it)")
        if not SAFE_NAME.fullmatch(name):
            raise ConfigError(f"{where}controllers: {entry!r} is named {name!r}; expected a name of letters, digits "
                              "and _ . + - (it names the run directories; a [controller.NAME] table names it)")
        if name in out:
            raise ConfigError(f"{where}controllers: two controllers are named {name!r}; expected distinct names")
        out[name] = loaded
    return out


def _table_controller(name: str, table: dict, path: Path) -> LoadedController:
    what = f"[controller.{name}]"
    unknown = sorted(set(table) - set(CONTROLLER_KEYS))
    if unknown:
        raise ConfigError(f"{path}: {what}: unknown key {unknown[0]}; expected spec and config or settings")
    spec = table.get("spec", name if name in LAW_NAMES else None)
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"{path}: {what}: spec must be a controller (FILE.py:Class, package.module:Class or an "
                          f"installed name), got {spec!r}")
    if "config" in table and "settings" in table:
        raise ConfigError(f"{path}: {what}: config and settings both given; expected one of them")
    settings = table.get("settings", {})
    if not isinstance(settings, dict):
        raise ConfigError(f"{path}: {what}: settings must be a table, got {settings!r}")
    if "config" in table:
        config = table["config"]
        file = path.parent / config if isinstance(config, str) else None
        if file is None or not file.is_file():
            raise ConfigError(f"{path}: {what}: config {config!r}: no such file ({file}); expected a TOML file of "
                              "the controller's settings, relative to the plan")
        settings = read_settings(file)
    if spec in LAW_NAMES:
        if spec != name:
            raise ConfigError(f"{path}: {what}: spec {spec!r} is a built-in law; expected its settings in a table "
                              f"named by it ([controller.{spec}])")
        return load_controller(spec, settings)
    loaded = _load(spec, settings, path, what)
    return dataclasses.replace(loaded, source=dataclasses.replace(loaded.source, name=name))


def _load(spec: str, settings: dict, path: Path, what: str) -> LoadedController:
    """load_controller with a FILE.py:Class taken relative to the plan's directory."""
    where, sep, attr = spec.rpartition(":")
    if sep and (where.endswith(".py") or "/" in where or os.sep in where):
        file = Path(where) if Path(where).is_absolute() else path.parent / where
        spec = f"{os.path.relpath(file.resolve(), Path.cwd())}:{attr}"
    try:
        return load_controller(spec, settings)
    except InputError as exc:
        raise ConfigError(f"{path}: {what}: {exc}") from None


# ---- order ---------------------------------------------------------------------------------------

def run_id(maneuver: str, speed_kph: float, controller: str, repeat: int) -> str:
    """The run's name in the manifest and its directory's: a CSV steering profile is named by its file's stem and
    a hash of its path (a path's slashes must not choose where the run is written)."""
    if sim_maneuvers.is_csv(maneuver):
        maneuver = f"{Path(maneuver).stem}-{sha256_text(maneuver)[:8]}"
    return f"{maneuver}-{speed_kph:g}kph-{controller}-r{repeat}"


def planned_runs(plan: CampaignPlan) -> list[Entry]:
    """Every run of the plan, in the seeded random order (random.Random(seed).shuffle: stable across
    platforms and Python versions)."""
    runs = [Entry(run_id(m, s, c, r), m, s, c, r) for m in plan.maneuvers for s in plan.speeds_kph
            for c in plan.controllers for r in range(1, plan.repeats + 1)]
    random.Random(plan.seed).shuffle(runs)
    return runs


def utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def open_campaign(loaded: LoadedPlan, campaign_dir: str | Path) -> Manifest:
    """The campaign's manifest: created (with the seeded order) in a new or empty directory, or read back
    to resume. A manifest made from another plan (its hash differs) is refused, not overwritten."""
    campaign_dir = Path(campaign_dir)
    if manifest_path(campaign_dir).exists():
        manifest = read_manifest(campaign_dir)
        if manifest.plan_sha256 != loaded.sha256:
            raise CampaignError(f"{campaign_dir}: its manifest was made from another plan (sha256 "
                                f"{manifest.plan_sha256[:12]}, this plan {loaded.sha256[:12]}); expected the same "
                                f"plan to resume, or a new campaign directory")
        before = manifest.plan.get("controller_sources", {})
        for name, now in loaded.sources().items():
            was = before.get(name)
            if was is not None and (was["sha256"], was["settings"]) != (now["sha256"], now["settings"]):
                what = "source" if was["sha256"] != now["sha256"] else "settings"
                raise CampaignError(f"{campaign_dir}: controller {name}'s {what} changed since the campaign began "
                                    f"({now['origin']}: SHA-256 {str(was['sha256'])[:12]} then, "
                                    f"{str(now['sha256'])[:12]} now); expected the same controller to resume, or a "
                                    "new campaign directory")
        return manifest
    if campaign_dir.exists() and any(campaign_dir.iterdir()):
        raise CampaignError(f"{campaign_dir}: not empty and no {manifest_path(campaign_dir).name}; expected a new "
                            f"or empty directory, or a campaign directory to resume")
    make_output_dir(campaign_dir)
    plan = loaded.plan
    manifest = Manifest(name=plan.name, plan=loaded.table(), plan_sha256=loaded.sha256, emulated=plan.emulated,
                        entries={e.id: e for e in planned_runs(plan)}, created_utc=utc_now())
    write_manifest(campaign_dir, manifest)
    return manifest


# ---- each run's specification ----------------------------------------------------------------------

def run_request(loaded: LoadedPlan, entry: Entry, runs_dir: Path, bus: str | None = None):
    """The rig.hil.runspec.RunRequest of a planned run: the plan's keys over its `config` file's tables, as
    `rig run` reads its options over its --config file. bus: INTERFACE:CHANNEL (default: the plan's `bus`,
    else the config file's [bus], else virtual:rig)."""
    from rig.hil import runspec
    from rig.hil.busconfig import BusConfig
    from rig.hil.session import SessionConfig
    plan = loaded.plan
    source = loaded.config_path()
    file_cfg = runspec.read_run_config(source)
    bus = bus or plan.bus
    bus_config = (BusConfig.parse(bus) if bus is not None else runspec.file_bus(file_cfg, source)
                  or BusConfig.parse("virtual:rig"))
    loop = runspec.loop_config(file_cfg, source, runspec.LoopOverrides(rate_scale=plan.rate_scale,
                                                                        rate_hz=plan.rate_hz))
    session = runspec.config_table(SessionConfig, file_cfg, "session", source)
    if plan.min_battery_V is not None:
        session = dataclasses.replace(session, min_battery_V=plan.min_battery_V)
    from runformat.run import RunMetadata
    metadata = runspec.config_table(RunMetadata, file_cfg, "metadata", source)  # site, surface, ... into run.json
    return runspec.RunRequest(
        car=plan.car, maneuver=entry.maneuver, speed_kph=entry.speed_kph, controller=loaded.controller(entry.controller),
        controller_settings_source=f"{loaded.path}: controller {entry.controller}", speed_basis=plan.speed_basis,
        direction=plan.direction, duration_s=plan.duration_s, bus=bus_config, loop=loop, session=session,
        runs_dir=runs_dir, emulate_car=plan.emulate_car or file_cfg.get("emulator", {}).get("car"),
        run_metadata=metadata)


def run_spec(loaded: LoadedPlan, entry: Entry, campaign_dir: Path, bus: str | None = None):
    """The rig.hil.session.RunSpec of a planned run (rig.hil.runspec.build_run_spec, as `rig run` builds it),
    recorded under campaign_dir/runs/<run id>/."""
    from rig.hil.runspec import build_run_spec
    return build_run_spec(run_request(loaded, entry, Path(campaign_dir) / "runs" / entry.id, bus))


# ---- the pre-run check ---------------------------------------------------------------------------

@dataclass(frozen=True)
class CheckResult:
    """What the pre-run check found; `problems` empty when the run may go."""

    car_state: str | None
    battery_V: float | None
    faults: tuple[str, ...]
    frames: int
    rejected: int
    error_frames: int
    bus_state: str
    last_run: str | None
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems

    def line(self) -> str:
        battery = f"{self.battery_V:.2f} V" if self.battery_V is not None else "unknown"
        return (f"car {self.car_state or 'not heard'}, battery {battery}, bus {self.bus_state}: {self.frames} frames, "
                f"{self.rejected} rejected, {self.error_frames} error frames; last run: {self.last_run or 'none'}"
                + (f"; PROBLEMS: {'; '.join(self.problems)}" if self.problems else ""))

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def listen_check(bus: can.BusABC, window_s: float, last_run: str | None = None,
                 min_battery_V: float | None = None, codec: Codec | None = None) -> CheckResult:
    """Listen to the bus for window_s: the car's CAR_STATUS (state, faults, battery), how many frames came and
    how many failed the contract's checks (CRC, length, range, unknown ID), and python-can's bus state."""
    codec = codec or Codec()
    frames = rejected = error_frames = 0
    status = None
    deadline = time.monotonic() + window_s
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=min(left, 0.05))
        if msg is None:
            continue
        if msg.is_error_frame:
            error_frames += 1
            continue
        frames += 1
        try:
            decoded = codec.decode(msg)
        except FrameError:
            rejected += 1
            continue
        if decoded.name == "CAR_STATUS":
            status = decoded.values
    state = CarState(int(status["state"])).name if status is not None else None
    faults = tuple(sorted(k for k, v in (status or {}).items() if k.startswith("fault_") and v))
    battery = float(status["battery_V"]) if status is not None else None
    bus_state = getattr(getattr(bus, "state", None), "name", "ACTIVE") or "ACTIVE"
    problems = []
    if status is None:
        problems.append(f"no valid CAR_STATUS within {window_s:g} s")
    elif state not in ("DISARMED", "BOOT"):
        problems.append(f"car state {state}, expected DISARMED (`rig car clear-estop` clears an E-stop or a fail-safe)")
    if "fault_low_battery" in faults:
        problems.append(f"the car reports a low battery ({battery:.2f} V)")
    elif battery is not None and min_battery_V is not None and battery < min_battery_V:
        problems.append(f"battery {battery:.2f} V, expected at least {min_battery_V:g} V (min_battery_V)")
    if rejected:
        problems.append(f"{rejected} of {frames} frames failed the contract's checks")
    if error_frames:
        problems.append(f"{error_frames} CAN error frames")
    if bus_state not in ("ACTIVE",):
        problems.append(f"bus state {bus_state}")
    return CheckResult(state, battery, faults, frames, rejected, error_frames, bus_state, last_run, tuple(problems))


# ---- the loop over the runs ----------------------------------------------------------------------

@dataclass(frozen=True)
class RunReport:
    """What `execute` returns for one run: where it is recorded, whether it counts as done, and why not."""

    run_dir: Path | None
    done: bool
    status: str
    interrupted: bool = False


@dataclass
class CampaignResult:
    """How a campaign command ended."""

    done: int
    left: int
    attempted: int
    failed: list[str]
    stopped: str | None  # why the campaign stopped before the end (operator q, Ctrl-C), else None
    elapsed_s: float

    @property
    def complete(self) -> bool:
        return self.left == 0


def _save(campaign_dir: Path, manifest: Manifest, entry: Entry, attempt: Attempt, index: int | None = None) -> None:
    if index is None:
        entry.attempts.append(attempt)
    else:
        entry.attempts[index] = attempt
    entry.status = attempt.status
    if attempt.status == "done":
        entry.run_dir = attempt.run_dir
    write_manifest(campaign_dir, manifest)


def last_outcome(manifest: Manifest) -> str | None:
    """The latest attempt of any run: 'fishhook-40kph-none-r1: done (complete)'."""
    latest = None
    for e in manifest.entries.values():
        for a in e.attempts:
            if latest is None or a.started_utc > latest[1].started_utc:
                latest = (e, a)
    return None if latest is None else f"{latest[0].id}: {latest[1].status}" + (
        f" ({latest[1].detail})" if latest[1].detail else "")


def eta_text(durations: list[float], left: int) -> str:
    if not durations or not left:
        return "-" if left else "0 s"
    s = sum(durations) / len(durations) * left
    return f"{s / 60:.1f} min" if s >= 90 else f"{s:.0f} s"


Prompt = Callable[[Entry, int, int, "CheckResult | None"], str]  # -> "" (go), "s" (skip) or "q" (stop)


def run_campaign(manifest: Manifest, campaign_dir: str | Path, execute: Callable[[Entry], RunReport],
                 check: Callable[[str | None], CheckResult] | None = None, prompt: Prompt | None = None,
                 progress: Callable[[str], None] = log.info) -> CampaignResult:
    """Attempt every run not done yet, in the manifest's order, once each.

    Per run: the pre-run check (`check(last_outcome)`; on a real car the operator sees its findings at the
    prompt, on the emulated car a failed check fails the run), the operator's `prompt` (None: no prompt),
    `execute(entry)`, the manifest rewritten. An interrupted run (Ctrl-C) or `q` stops the campaign; a
    failed run is recorded and the campaign goes on. A crash leaves the entry `running`: the next command
    records that attempt as interrupted and runs it again."""
    campaign_dir = Path(campaign_dir)
    started = time.monotonic()
    for entry in manifest.entries.values():  # a crash's leftovers
        for i, a in enumerate(entry.attempts):
            if a.status == "running":
                entry.attempts[i] = dataclasses.replace(a, status="interrupted",
                                                        detail="the campaign process ended during the run")
        if entry.status == "running":
            entry.status = "interrupted"
    write_manifest(campaign_dir, manifest)
    todo = [e for e in manifest.entries.values() if e.status != "done"]
    total = len(manifest.entries)
    durations: list[float] = []
    failed: list[str] = []
    stopped = None
    attempted = 0
    for entry in todo:
        done = sum(e.status == "done" for e in manifest.entries.values())
        progress(f"[{done}/{total} done, {total - done} left, ETA {eta_text(durations, total - done)}] "
                 f"next: {entry.id} (maneuver {entry.maneuver}, {entry.speed_kph:g} km/h, {entry.controller}, "
                 f"repeat {entry.repeat})")
        t_start = time.monotonic()
        finding = check(last_outcome(manifest)) if check is not None else None
        if finding is not None:
            progress(f"  pre-run check: {finding.line()}")
        if prompt is not None:
            answer = prompt(entry, done, total, finding).strip().lower()
            if answer == "q":
                stopped = "the operator stopped the campaign (q)"
                break
            if answer == "s":
                _save(campaign_dir, manifest, entry, Attempt("skipped", utc_now(), detail="skipped by the operator",
                                                             check=finding.as_dict() if finding else None))
                progress(f"  skipped {entry.id} (it stays to be done)")
                continue
        elif finding is not None and not finding.ok:
            _save(campaign_dir, manifest, entry, Attempt("failed", utc_now(), detail="pre-run check: " +
                                                         "; ".join(finding.problems), check=finding.as_dict()))
            failed.append(entry.id)
            continue
        attempt = Attempt("running", utc_now(), check=finding.as_dict() if finding else None)
        _save(campaign_dir, manifest, entry, attempt)
        attempted += 1
        try:
            report = execute(entry)
        except KeyboardInterrupt:
            report = RunReport(None, False, "interrupted (Ctrl-C between the loop's runs)", interrupted=True)
        except Exception as exc:  # noqa: BLE001 - a failed run is recorded; the campaign goes on
            log.exception("run %s failed", entry.id)
            report = RunReport(None, False, f"{type(exc).__name__}: {exc}")
        elapsed = time.monotonic() - t_start
        status = "done" if report.done else ("interrupted" if report.interrupted else "failed")
        rel = str(report.run_dir.relative_to(campaign_dir)) if report.run_dir is not None else None
        _save(campaign_dir, manifest, entry, dataclasses.replace(attempt, status=status, run_dir=rel,
                                                                 detail=report.status, duration_s=elapsed), index=-1)
        if report.done:
            durations.append(elapsed)
        else:
            failed.append(entry.id)
        progress(f"  {entry.id}: {status} ({report.status}) in {elapsed:.1f} s")
        if report.interrupted:
            stopped = f"interrupted during {entry.id}"
            break
    done = sum(e.status == "done" for e in manifest.entries.values())
    progress(f"[{done}/{total} done, {total - done} left]" + (f" stopped: {stopped}" if stopped else ""))
    return CampaignResult(done, total - done, attempted, failed, stopped, time.monotonic() - started)


# ---- the SIL's prediction ------------------------------------------------------------------------

def ensure_sil_prediction(manifest: Manifest, campaign_dir: str | Path, spec_for: Callable[[Entry], object],
                          progress: Callable[[str], None] = log.info) -> Path:
    """The SIL's prediction of every test of the campaign (once; kept in sil_prediction.json, written through
    runformat.sil_prediction): the rig's model car, the run's own maneuver (same speed, direction, duration)
    and controller settings, rig.studies.sil.run_sil, and the same maneuver-phase peaks of the controller's
    estimates as the car's runs get in the report."""
    from rig.studies.sil import run_sil
    from validation.campaign_report import estimate_peaks
    campaign_dir = Path(campaign_dir)
    path = campaign_dir / SIL_PREDICTION
    if manifest.sil_prediction and path.exists():
        return path
    tests = list(dict.fromkeys(e.test for e in manifest.entries.values()))
    rows = []
    t0 = time.monotonic()
    for maneuver, speed_kph, controller in tests:
        spec = spec_for(Entry("sil", maneuver, speed_kph, controller, 0))
        sil = run_sil(spec.car, spec.maneuver, spec.controller, config=spec.controller_config,
                      seed=int(manifest.plan["seed"]), stop_at_two_wheel_lift=False)
        s = sil.series
        peaks = estimate_peaks(roll_rad=s["roll_est_rad"], ltr=s["ltr_est"], roll_rate_radps=s["roll_rate_est_radps"],
                               speed_mps=s["speed_est_mps"])
        truth = estimate_peaks(roll_rad=s["roll_rad"], ltr=s["ltr"], roll_rate_radps=s["roll_rate_radps"],
                               speed_mps=s["speed_mps"])
        rows.append(SilTest(maneuver=maneuver, speed_kph=speed_kph, controller=controller, car=spec.car.name,
                            speed_mps=spec.maneuver.speed_mps, duration_s=spec.maneuver.duration_s,
                            rate_hz=sil.rate_hz, estimate=Peaks(**peaks), truth=Peaks(**truth),
                            two_wheel_lift=sil.two_wheel_lift_time_s is not None))
    write_sil_prediction(path, SilPrediction(model_car=manifest.plan["car"], rows=tuple(rows),
                                             seed=manifest.plan["seed"]))
    progress(f"SIL prediction of {len(tests)} tests in {time.monotonic() - t0:.1f} s: {path}")
    manifest.sil_prediction = SIL_PREDICTION
    write_manifest(campaign_dir, manifest)
    return path
