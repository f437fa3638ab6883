"""`rig demo`: the embedded default job. The emulated 1/10 car and the rig's loop on a virtual CAN bus in
this process, a fishhook at the 50 km/h-equivalent speed without and with control, a comparison table,
then the validation report (sim vs measured) of both runs."""
from __future__ import annotations

import contextlib
import math
import threading
import uuid
from pathlib import Path

import numpy as np

import sim
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run as run_emulator
from rig.busconfig import BusConfig
from rig.cli import CliError, busargs, run_cmd
from rig.loop import StopFlag
from rig.record import read_trace
from rig.scheduler import RealtimeRequest, apply_realtime
from rig.session import RunSpec
from rig.timing import describe

DEMO_CAR = "scale10"
DEMO_SPEED_KPH = 50.0


def register(sub) -> None:
    p = sub.add_parser("demo", help="the embedded default run (the README's main command)",
                       description="The emulated 1/10 car and the HIL loop on a virtual bus: a fishhook at the "
                                   "50 km/h-equivalent speed without and with control, then the validation report.")
    busargs.add_bus_arguments(p, default="a fresh virtual bus per run")
    run_cmd.add_loop_arguments(p)
    p.set_defaults(runs_dir=Path("runs/demo"))
    p.add_argument("--no-report", action="store_true", help="skip the sim-vs-measured report")
    p.set_defaults(func=main)


class EmulatedCarThread:
    """The emulated car running in a thread on its own connection to a bus; `error` if it died."""

    def __init__(self, car: EmulatedCar, bus, stop: threading.Event, realtime: RealtimeRequest = RealtimeRequest()):
        self.car, self.bus, self.stop, self.realtime = car, bus, stop, realtime
        self.error: BaseException | None = None
        self.stats = None
        self.thread = threading.Thread(target=self._run, name="emulated-car", daemon=True)

    def _run(self) -> None:
        self.realtime_report = apply_realtime(self.realtime)
        try:
            self.stats = run_emulator(self.bus, self.car, self.stop)
        except BaseException as exc:  # noqa: BLE001 - reported by the caller (e.g. the plant diverged)
            self.error = exc


@contextlib.contextmanager
def emulated_car(params: sim.VehicleParams, bus_config: BusConfig, rate_scale: float = 1.0,
                 speed_mps: float | None = None, realtime: RealtimeRequest = RealtimeRequest(), **config):
    """Run the emulated car (firmware_proto.emulator) in a thread on the bus for the duration of the block."""
    emu_config = EmulatorConfig(rate_scale=rate_scale, initial_speed_mps=speed_mps or 0.0, **config)
    car = EmulatedCar(params, emu_config)
    car.model.step(car.state, car.inputs, car.dt_s)  # compile/load the plant kernel before the clock starts
    bus = bus_config.open()
    stop = threading.Event()
    worker = EmulatedCarThread(car, bus, stop, realtime)
    worker.thread.start()
    try:
        yield worker
    finally:
        stop.set()
        worker.thread.join(timeout=5.0)
        bus.shutdown()


def validation_report(run_dirs: list[Path], out_dir: Path) -> dict:
    """The sim-vs-measured report of the runs (validation.report.make_report): paths of html, markdown, rrd."""
    from validation.report import make_report
    return make_report([str(d) for d in run_dirs], str(out_dir))


def maneuver_peaks(run_dir: Path) -> dict:
    """Peaks of the rig's measured estimates over the maneuver phase of a run."""
    table = read_trace(run_dir / "trace.arrow")
    phase = np.asarray(table.column("phase").to_pylist())
    sel = phase == "maneuver"
    if not sel.any():
        return {"peak_roll_rad": math.nan, "peak_abs_ltr": math.nan, "peak_roll_rate_radps": math.nan,
                "speed_lost_mps": math.nan, "peak_brake_torque_Nm": math.nan}
    col = {n: table.column(n).to_numpy(zero_copy_only=False)[sel] for n in
           ("roll_est_rad", "ltr_est", "roll_rate_est_radps", "speed_est_mps", *(
               f"brake_torque_cmd_{w}_Nm" for w in sim.WHEELS))}
    torque = np.column_stack([col[f"brake_torque_cmd_{w}_Nm"] for w in sim.WHEELS])
    return {"peak_roll_rad": float(np.nanmax(np.abs(col["roll_est_rad"]))),
            "peak_abs_ltr": float(np.nanmax(np.abs(col["ltr_est"]))),
            "peak_roll_rate_radps": float(np.nanmax(np.abs(col["roll_rate_est_radps"]))),
            "speed_lost_mps": float(col["speed_est_mps"][0] - col["speed_est_mps"][-1]),
            "peak_brake_torque_Nm": float(np.nanmax(torque))}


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
    rows.append(("overruns", *(f"{o.result.timing['overruns']} of {o.result.timing['ticks']}"
                               for o in outcomes.values())))
    rows.append(("timing budget", *("kept" if o.result.timing["budget"]["within_budget"] else "BROKEN"
                                    for o in outcomes.values())))
    return rows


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
        print(f"fishhook on the emulated {spec.car.name}, {spec.speed_note}, controller {name}, "
              f"loop at {spec.loop.rate_hz:g} Hz on {spec.bus.name} ...", flush=True)
        stop = StopFlag()
        outcome = run_cmd.execute(spec, stop, emulate=True, emulator_speed_mps=spec.maneuver.speed_mps)
        outcomes[name] = outcome
        print(f"  {outcome.result.status}")
        for line in describe(outcome.result.timing):
            print("    " + line)
        if stop.is_set():
            break
    print("\nfishhook at 50 km/h-equivalent, open loop vs closed loop (the rig's own measurements):")
    print_rows(comparison_rows(outcomes))
    run_dirs = [o.run_dir for o in outcomes.values()]
    report, report_error = None, None
    if not args.no_report:
        out = Path(args.runs_dir) / f"report_{run_dirs[-1].name}"
        try:
            report = validation_report(run_dirs, out)
        except Exception as exc:  # noqa: BLE001 - the runs are recorded whatever the report does; fail below
            report_error = f"{type(exc).__name__}: {exc}"
            print(f"validation report failed: {report_error}")
    print("\nrun directories:")
    for d in run_dirs:
        print(f"  {d}   (rerun: {d / 'run.rrd'})")
    if report:
        print(f"report: {report['html']}  (markdown {report['markdown']}, rerun {report['rrd']})")
    if not all(o.result.ok for o in outcomes.values()):
        raise CliError("a demo run did not complete: " + "; ".join(o.result.status for o in outcomes.values()))
    if report_error:
        raise CliError(f"the validation report failed: {report_error}")
    return 0
