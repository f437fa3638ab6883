"""`rig demo`: the embedded default job, the study end to end. The emulated as-built 1/10 car
(`scale10_asbuilt`, rig.hil.harness) is driven by the rig's loop, whose model is the nominal `scale10`: a
fishhook at the 50 km/h-equivalent speed without and with control and a comparison table; then the
validation report of the nominal model against both runs (the mismatch), the identification of the car
from them, the report again with the identified car file, and the before/after table (rig.campaign.demo).
This module parses and prints."""
from __future__ import annotations

import logging
import math
import uuid
from pathlib import Path

from rollover.errors import RunFailed
from rig.cli import busargs, run_cmd
from rig.campaign.demo import identify_and_report, maneuver_peaks, validation_report
from rig.hil.loop import StopFlag
from rig.hil.session import RunSpec
from rig.hil.timing import describe

DEMO_CAR = "scale10"
DEMO_DRIVEN_CAR = "scale10_asbuilt"
DEMO_SPEED_KPH = 50.0


def register(sub) -> None:
    p = sub.add_parser("demo", help="the embedded default run (the README's main command)",
                       description="The emulated 1/10 car and the HIL loop on a virtual bus: a fishhook at the "
                                   "50 km/h-equivalent speed without and with control, then the validation report.")
    busargs.add_bus_arguments(p, default="a fresh virtual bus per run")
    run_cmd.add_loop_arguments(p)
    run_cmd.add_emulate_car_argument(p, DEMO_DRIVEN_CAR)
    p.set_defaults(runs_dir=Path("runs/demo"))
    p.add_argument("--no-report", action="store_true", help="skip the sim-vs-measured reports and the identification")
    p.set_defaults(func=main)


def comparison_rows(outcomes: dict) -> list[tuple[str, ...]]:
    """The demo table: one column per controller."""
    names = list(outcomes)
    peaks = {n: maneuver_peaks(o.run_dir) for n, o in outcomes.items()}
    base = peaks[names[0]]

    def rel(n: str, key: str) -> str:
        if n == names[0] or not base[key]:
            return ""
        return f" ({(peaks[n][key] / base[key] - 1) * 100:+.1f} %)"

    rows = [("", *names),
            ("status", *(o.result.status for o in outcomes.values())),
            ("peak roll (rig estimate)", *(f"{math.degrees(peaks[n]['peak_roll_rad']):.2f} deg{rel(n, 'peak_roll_rad')}"
                                           for n in names)),
            ("peak |LTR| (rig estimate)", *(f"{peaks[n]['peak_abs_ltr']:.3f}{rel(n, 'peak_abs_ltr')}" for n in names)),
            ("peak roll rate", *(f"{math.degrees(peaks[n]['peak_roll_rate_radps']):.1f} deg/s" for n in names)),
            ("speed lost", *(f"{peaks[n]['speed_lost_mps'] * 3.6:.2f} km/h" for n in names)),
            ("peak brake torque", *(f"{peaks[n]['peak_brake_torque_Nm']:.3f} N*m" for n in names))]
    for key, label in (("wake_lateness_s", "wake lateness p50/p99"), ("sensor_to_brake_latency_s",
                                                                      "sensor->brake p50/p99")):
        rows.append((label, *(f"{o.result.timing[key]['p50'] * 1e6:.0f} / {o.result.timing[key]['p99'] * 1e6:.0f} us"
                              if o.result.timing[key]['p99'] is not None else "-" for o in outcomes.values())))
    rows.append(("samples missed (car late)", *(f"{o.result.timing.get('samples_missed', 0)} of "
                                                f"{o.result.timing['ticks']}" for o in outcomes.values())))
    rows.append(("overruns", *(f"{o.result.timing['overruns']} of {o.result.timing['ticks']}"
                               for o in outcomes.values())))
    rows.append(("timing budget", *("kept" if o.result.timing["budget"]["within_budget"] else "BROKEN"
                                    for o in outcomes.values())))
    return rows


def print_story(story) -> None:
    """Identification estimates and the before/after table (R per run and channel, verdicts)."""
    r = story.identified
    print(f"\nidentified from {len(r.before)} runs ({r.n_evaluations} model runs): car file {story.car_file}")
    for e in r.estimates.values():
        print(f"  {e.name:<15} {e.nominal:9.4g} -> {e.value:9.4g} {e.unit:<10} x{e.factor:.3f}  "
              f"95 % {e.ci95[0]:.4g} .. {e.ci95[1]:.4g}")
    for line in r.unidentifiable:
        print(f"  not separable: {line}")
    runs = list(dict.fromkeys(row["run"] for row in story.rows))
    table = [("channel", *(f"{run.split('_', 1)[-1]}: R nominal -> identified" for run in runs))]
    for channel in dict.fromkeys(row["channel"] for row in story.rows):
        cells = []
        for run in runs:
            row = next(x for x in story.rows if x["run"] == run and x["channel"] == channel)
            cells.append(f"{row['R_before']:.3f} {row['grade_before']:<9} -> {row['R_after']:.3f} {row['grade_after']}")
        key = next(x["key"] for x in story.rows if x["channel"] == channel)
        table.append((channel + (" *" if key else ""), *cells))
    word = {True: "PASS", False: "FAIL"}
    table.append(("verdict (* key channels)", *(f"{word[story.verdicts[run][0]]} -> {word[story.verdicts[run][1]]}"
                                                for run in runs)))
    print("\nthe model against the as-built car, before and after identification (ISO/TS 18571 R, grade):")
    print_rows(table)


def print_rows(rows: list[tuple[str, ...]]) -> None:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)))


def main(args) -> int:
    args.car, args.speed_kph, args.speed_basis = DEMO_CAR, DEMO_SPEED_KPH, "full-scale"
    args.maneuver, args.direction, args.duration_s = "fishhook", "left", None
    own_bus = busargs.no_bus(args)  # else every run on the bus the options name (a car process on vcan0, ...)
    controllers = ["none", args.controller] if args.controller != "none" else ["none"]
    outcomes = {}
    for name in controllers:
        if own_bus:
            args.bus = f"virtual:demo-{uuid.uuid4().hex[:8]}"
        args.controller = name
        spec: RunSpec = run_cmd.build_spec(args)
        where = f" on {spec.bus.name}" if args.car_mode == "thread" else ""
        print(f"fishhook on the emulated {spec.driven_car.name} (the rig's model: {spec.car.name}), {spec.speed_note}, "
              f"controller {name}, loop at {spec.loop.rate_hz:g} Hz{where} ...", flush=True)
        stop = StopFlag()
        outcome = run_cmd.execute(spec, stop, emulate=True, emulator_speed_mps=spec.maneuver.speed_mps,
                                  car_mode=args.car_mode, firmware_core=args.firmware)
        outcomes[name] = outcome
        print(f"  {outcome.result.status}")
        for line in describe(outcome.result.timing):
            print("    " + line)
        if stop.is_set():
            break
    print("\nfishhook at 50 km/h-equivalent, open loop vs closed loop (the rig's own measurements):")
    print_rows(comparison_rows(outcomes))
    run_dirs = [o.run_dir for o in outcomes.values()]
    story, report_error = None, None
    if not args.no_report:
        out = Path(args.runs_dir) / f"validation_{run_dirs[-1].name}"
        try:
            print(f"\nvalidating the {DEMO_CAR} model against the runs, identifying the car, validating again ...",
                  flush=True)
            before = validation_report(run_dirs, out / "report_nominal")
            story = identify_and_report(run_dirs, out, before)
        except Exception as exc:  # noqa: BLE001 - the runs are recorded whatever the report does; fail below
            report_error = f"{type(exc).__name__}: {exc}"
            print(f"validation failed: {report_error}")
            logging.getLogger(__name__).debug("the validation's traceback (-v shows it)", exc_info=True)
    if story is not None:
        print_story(story)
    print("\nrun directories:")
    for d in run_dirs:
        print(f"  {d}   (rerun: {d / 'run.rrd'})")
    if story is not None:
        print(f"report, nominal model:    {story.report_before['html']}")
        print(f"report, identified model: {story.report_after['html']}  (car file {story.car_file})")
    if not all(o.result.ok for o in outcomes.values()):
        raise RunFailed("a demo run did not complete: " + "; ".join(o.result.status for o in outcomes.values()))
    if report_error:
        raise RunFailed(f"the validation failed: {report_error}")
    return 0
