"""`rig campaign PLAN.toml`: a whole study, resumable (rig.campaign.campaign), then its report
(validation.campaign_report). Each run is built as `rig run` builds it (rig.campaign.campaign.run_spec over
rig.hil.runspec.build_run_spec). This module parses and prints."""
from __future__ import annotations

import contextlib
import uuid
from pathlib import Path

from rig.campaign import campaign as camp
from rig.hil import harness
from rig.hil.busconfig import BusOpenError
from rig.cli import CliError, run_cmd
from rig.cli.options import input_file, output_dir, preset_or_file, out_path
from rig.hil.loop import StopFlag
from rollover.settings import ConfigError
from rig.hil.bus_capacity import assess
from rig.hil.check_record import DEFAULT_CHECKS_DIR, require_check


def register(sub) -> None:
    p = sub.add_parser("campaign", help="run a study from a plan (maneuvers x speeds x controllers x repeats), "
                                        "resumable, then its report",
                       description="Runs every planned run in a seeded random order, keeping manifest.json in the "
                                   "campaign directory: run the same command again to resume after a crash, Ctrl-C "
                                   "or failed run. On a real car the operator is prompted between runs; on the "
                                   "emulated car (--emulate-car or the plan's emulate_car) there is no prompt. "
                                   "Then writes the campaign report (car vs SIL prediction, model validation).")
    p.add_argument("plan", type=input_file, metavar="PLAN.toml",
                   help="the campaign plan, e.g. campaigns/seed-study.toml")
    p.add_argument("--out", type=out_path, default=None,
                   help="campaign directory (default: runs/campaign/<plan name>; the same one resumes)")
    p.add_argument("--emulate-car", metavar="FILE|PRESET", default=None, type=preset_or_file,
                   help="run on the emulated car driving this parameter set (overrides the plan's emulate_car)")
    p.add_argument("--rate-scale", type=float, default=None,
                   help="the loop's rate scale for every run (overrides the plan's rate_scale), e.g. 0.5 on a busy machine")
    p.add_argument("--report-only", action="store_true", help="write the report of the runs done so far, run nothing")
    p.add_argument("--no-report", action="store_true", help="run, but do not write the report")
    p.add_argument("--no-validation", action="store_true",
                   help="report without the model-validation scores (faster)")
    g = p.add_argument_group("arming a real car (a plan without emulate_car)")
    g.add_argument("--yes", action="store_true",
                   help="no prompt between runs (scripted use); without it each run waits for the operator, and a "
                        "campaign on a real car is refused when stdin is not a terminal")
    g.add_argument("--checks-dir", type=out_path, default=DEFAULT_CHECKS_DIR,
                   help=f"where `rig check` wrote the car's check record (default {DEFAULT_CHECKS_DIR})")
    g.add_argument("--skip-check", action="store_true",
                   help="run a real car without a passed check record newer than its car file (recorded in run.json)")
    p.set_defaults(func=main)


def spec_for(plan, loaded, entry, campaign_dir: Path):
    """The RunSpec of a planned run (rig.campaign.campaign.run_spec: the builder `rig run` uses)."""
    # the emulated car runs in this process: a virtual bus of its own per run (python-can `virtual`)
    bus = f"virtual:campaign-{uuid.uuid4().hex[:8]}" if plan.emulated else plan.bus
    return camp.run_spec(loaded, entry, campaign_dir, bus)


def make_execute(plan, loaded, campaign_dir: Path):
    def execute(entry) -> camp.RunReport:
        spec = spec_for(plan, loaded, entry, campaign_dir)
        stop = StopFlag()
        try:
            outcome = harness.run_with_car(spec=spec, stop=stop, emulate=plan.emulated,
                                           car_speed_mps=spec.maneuver.speed_mps,
                                           signals=lambda: run_cmd.signals_to(stop))
        except BusOpenError as exc:
            return camp.RunReport(None, False, str(exc))
        r = outcome.result
        budget_ok = r.timing["budget"]["within_budget"]
        status = r.status + ("" if budget_ok else "; timing budget BROKEN")
        battery = outcome.metadata.get("battery_V_at_arm")
        battery_ok = plan.min_battery_V is None or (battery is not None and battery >= plan.min_battery_V)
        if not battery_ok:  # the session refuses to arm below it; a run that started there anyway is not done
            shown = f"{battery:.2f} V" if battery is not None else "unknown"
            status += f"; battery at the start {shown}, below the plan's min_battery_V {plan.min_battery_V:g} V"
        if outcome.emulator_error is not None:
            status += f"; the emulated car stopped: {type(outcome.emulator_error).__name__}: {outcome.emulator_error}"
        done = (r.ok and outcome.emulator_error is None and not stop.is_set() and battery_ok
                and (budget_ok or not plan.require_timing_budget))
        return camp.RunReport(outcome.run_dir, done, status, interrupted=stop.is_set())
    return execute


def make_check(plan, loaded, campaign_dir: Path):
    """The pre-run check on the run's bus; on an emulated campaign, against the emulated car started for it."""
    def check(last: str | None) -> camp.CheckResult:
        probe = camp.Entry("check", plan.maneuvers[0], plan.speeds_kph[0], plan.controllers[0], 0)
        spec = spec_for(plan, loaded, probe, campaign_dir)
        window = plan.check_window_s / spec.loop.rate_scale
        car = (harness.emulated_car(params=spec.driven_car, bus_config=spec.bus, rate_scale=spec.loop.rate_scale)
               if plan.emulated else contextlib.nullcontext())
        try:
            with car:
                bus = spec.bus.open()
                try:
                    return camp.listen_check(bus, window, last_run=last, min_battery_V=plan.min_battery_V)
                finally:
                    bus.shutdown()
        except BusOpenError as exc:
            return camp.CheckResult(None, None, (), 0, 0, 0, "not open", last, (str(exc),))
    return check


def operator_prompt(entry, done: int, total: int, finding) -> str:
    """The prompt between runs on a real car."""
    if finding is not None and not finding.ok:
        print(f"  the pre-run check found problems: {'; '.join(finding.problems)}")
    try:
        return input(f"run {done + 1} of {total}: {entry.id}: reposition the car, press Enter; s skips, q stops: ")
    except EOFError:
        return "q"


def arming_gate(plan, loaded, campaign_dir: Path, args) -> None:
    """Before a campaign arms a real car: its check record (or --skip-check), the bus's capacity, and a terminal
    for the operator's prompts (or --yes). One line and exit 2 when refused."""
    import sys
    probe = camp.Entry("check", plan.maneuvers[0], plan.speeds_kph[0], plan.controllers[0], 0)
    spec = spec_for(plan, loaded, probe, campaign_dir)
    check = "skipped (--skip-check)" if args.skip_check else require_check(spec.car, spec.car_source, args.checks_dir)
    print(f"  car check: {check}", flush=True)
    capacity = assess(spec.bus, spec.loop.rate_scale)
    if not capacity.ok:
        print(f"  WARNING: {capacity.message}", flush=True)
    if not args.yes and not sys.stdin.isatty():
        raise CliError(f"not arming: a campaign on the real car {spec.car.name} asks the operator before every run, "
                       f"and stdin is not a terminal (pass --yes for scripted use)")


def default_dir(plan: camp.CampaignPlan) -> Path:
    return Path("runs") / "campaign" / plan.name


def main(args) -> int:
    try:
        loaded = camp.load_plan(args.plan, emulate_car=args.emulate_car, rate_scale=args.rate_scale)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    plan = loaded.plan
    out = output_dir(args.out or default_dir(plan), "--out")  # a path under a file, too long: one line, exit 2
    try:
        manifest = camp.open_campaign(loaded, out)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    counts = manifest.counts()
    if not plan.emulated and not args.report_only:
        arming_gate(plan, loaded, out, args)
    where = f"the emulated {plan.emulate_car}" if plan.emulated else "the car"
    print(f"campaign {plan.name}: {len(manifest.entries)} runs ({len(plan.maneuvers)} maneuvers x "
          f"{len(plan.speeds_kph)} speeds x {len(plan.controllers)} controllers x {plan.repeats} repeats, order seed "
          f"{plan.seed}) on {where}, model {plan.car}; {counts['done']} done; directory {out}", flush=True)
    result = None
    if not args.report_only:
        if counts["done"] < len(manifest.entries):
            camp.ensure_sil_prediction(manifest, out, lambda e: spec_for(plan, loaded, e, out), progress=print)
        try:
            result = camp.run_campaign(manifest, out, execute=make_execute(plan, loaded, out),
                                       check=make_check(plan, loaded, out),
                                       prompt=None if plan.emulated or args.yes else operator_prompt,
                                       progress=lambda line: print(line, flush=True))
        except KeyboardInterrupt:  # between runs (a run in progress disarms and is recorded as interrupted)
            counts = camp.read_manifest(out).counts()
            print(f"\nstopped (Ctrl-C) with {counts['done']} of {len(manifest.entries)} runs done; run the same "
                  f"command again to resume")
            return 130
        print(f"{result.done} of {result.done + result.left} runs done ({result.attempted} attempted in "
              f"{result.elapsed_s:.0f} s this time)" + (f"; failed or not done: {', '.join(result.failed)}"
                                                         if result.failed else ""))
        if not result.complete:
            print(f"run the same command again to resume: rig campaign {args.plan} --out {out}"
                  + (f" --emulate-car {args.emulate_car}" if args.emulate_car else "")
                  + (f" --rate-scale {args.rate_scale:g}" if args.rate_scale else ""))
    if not args.no_report:
        from validation.campaign_report import make_campaign_report
        paths = make_campaign_report(out, out / "report", validate=not args.no_validation)
        print(f"report: {paths['html']}, {paths['markdown']}, {paths['json']}")
        for line in paths["table"]:
            print("  " + line)
    return 0 if result is None or result.complete else 1
