"""`rig tune`: Ziegler-Nichols gains for the rollover PIDs, from the linearised model; printed and saved.

Without --controller: the built-in pid-ltr and pid-roll laws, written as a rig controller file. With
--controller FILE.py:Class (or package.module:Class, an installed name): a plain-Python PID that declares
`tunable_loop = "ltr"` or `"roll"` and takes settings kp, ki, kd (rig.control.tuning.TUNE_NEEDS), written as
its --controller-config table; any other controller is refused in one line naming what tune needs."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import tomli_w

import sim
from rig.cli import CliError
from rig.cli.controller_args import controller_spec, load
from rig.cli.options import inside, input_file, number, output_dir, output_file, preset_or_file, safe_name, out_path
from rig.cli.sim_cmd import FULL_SCALE_SPEED_KPH, load_car
from rig.control.config import load_config
from rig.control.tuning import LOOPS, TUNE_NEEDS, ZN_RULES, NoUltimateGain, steady_cornering, tune, tune_controller
from runformat import jsonio


def register(sub) -> None:
    p = sub.add_parser("tune", help="Ziegler-Nichols tuning of the PID laws against the model",
                       description="Linearise the model around a steady left turn, find the ultimate gain and "
                                   "period of the brake-torque -> roll / LTR loop, apply a ZN rule, detune.")
    p.add_argument("--car", default="suv", type=preset_or_file,
                   help=f"preset ({', '.join(sim.preset_names())}) or a car TOML file")
    p.add_argument("--rule", choices=sorted(ZN_RULES), default="zn-pid")
    p.add_argument("--loop", choices=(*LOOPS, "both"), default="both")
    p.add_argument("--speed-kph", type=number(*FULL_SCALE_SPEED_KPH, "km/h", "full-scale equivalent"), default=50.0,
                   help="cornering speed, full-scale equivalent")
    p.add_argument("--ay-g", type=number(0.0, 1.2, "g", "a steady turn the tires can hold", lo_open=True, hi_open=True),
                   default=0.5, help="steady lateral acceleration of the operating point, in (0, 1.2) g")
    p.add_argument("--detune", type=number(0.0, 1.0, "", "a factor on the ZN gains", lo_open=True), default=0.5,
                   help="factor on the ZN gains, in (0, 1] (1 = plain ZN)")
    p.add_argument("--config", type=input_file, default=None,
                   help="controller TOML to start from (thresholds, filters)")
    p.add_argument("--controller", type=controller_spec, default=None, metavar="SPEC",
                   help="a plain-Python PID to tune (FILE.py:Class, package.module:Class or an installed name) that "
                        "declares tunable_loop = \"ltr\" or \"roll\" and takes settings kp, ki, kd; its settings "
                        "file is written (default: the built-in pid-ltr and pid-roll, a controller file)")
    p.add_argument("--controller-config", type=input_file, default=None, metavar="FILE.toml",
                   help="the plain-Python controller's settings to start from (kp, ki, kd replaced)")
    p.add_argument("--out", type=out_path, default=None,
                   help="controller TOML to write (default runs/tune/CAR-RULE.toml, the car's name made a safe "
                        "file name; a .json with K_u, T_u beside)")
    p.set_defaults(func=run)


def run(args) -> int:
    car = load_car(args.car)
    config = load_config(args.config).for_car(car)  # a ConfigError is bad input: rig.cli answers it
    if args.controller is not None:
        loaded = load(args.controller, args.controller_config)
        if loaded.builtin is None:
            return _run_plain(args, car, config, loaded)
        if loaded.builtin not in ("pid-ltr", "pid-roll"):
            raise CliError(f"--controller {args.controller}: a built-in law without PID gains; rig tune tunes "
                           f"pid-ltr and pid-roll (without --controller), or a plain-Python controller with {TUNE_NEEDS}")
        args.loop = "ltr" if loaded.builtin == "pid-ltr" else "roll"
    if args.out is not None:
        out = output_file(args.out, "--out")
    else:  # the car's name comes from its file: it must not choose where the output goes
        out = inside(output_dir(Path("runs/tune"), "the default output runs/tune"),
                     f"{safe_name(car.name)}-{args.rule}.toml")
    speed = sim.car_speed_mps(car, args.speed_kph / 3.6)
    point = steady_cornering(car, speed, args.ay_g * sim.G_MPS2)
    print(f"{car.name}: steady left turn at {point.speed_mps * 3.6:.2f} km/h, a_y = {point.ay_mps2 / sim.G_MPS2:.3f} g, "
          f"road wheel {math.degrees(point.steer_rad):.2f} deg; rule {args.rule}, detune x{args.detune:g}")
    loops = LOOPS if args.loop == "both" else (args.loop,)
    results, changes = {}, {}
    for loop in loops:
        try:
            r = tune(car, config, loop, args.rule, point=point, detune=args.detune)
        except NoUltimateGain as exc:
            raise NoUltimateGain(f"{loop} loop: {exc}") from None
        unit = "N·m per unit LTR" if loop == "ltr" else "N·m/rad"
        g = r.gains
        print(f"  {loop:4s} loop: K_u = {r.ultimate_gain:.5g} {unit}, T_u = {r.ultimate_period_s:.4g} s -> "
              f"K_p = {g.kp:.4g}, K_i = {g.ki:.4g}, K_d = {g.kd:.4g}")
        results[loop] = {"ultimate_gain": r.ultimate_gain, "ultimate_period_s": r.ultimate_period_s,
                         "kp": g.kp, "ki": g.ki, "kd": g.kd, "unit": unit}
        changes["pid_ltr" if loop == "ltr" else "pid_roll"] = g
    tuned = dataclasses.replace(config, **changes)
    output_dir(out.parent, "--out", create=True)
    out.write_text(f"# rig tune --car {args.car} --rule {args.rule} --detune {args.detune:g} "
                   f"(at {args.speed_kph:g} km/h full-scale equivalent, {args.ay_g:g} g)\n" + config_to_toml(tuned))
    out.with_suffix(".json").write_text(jsonio.dumps(
        {"car": car.name, "rule": args.rule, "detune": args.detune, "speed_mps": point.speed_mps,
         "ay_mps2": point.ay_mps2, "steer_rad": point.steer_rad, "loops": results}))
    print(f"wrote {out} and {out.with_suffix('.json')} (use with: rig sil --config {out})")
    return 0


def _run_plain(args, car, config, loaded) -> int:
    """A plain-Python PID's gains, written as its settings table (--controller-config) with a .json beside."""
    if args.loop != "both":
        from rig.control.tuning import tunable_loop
        if tunable_loop(loaded) != args.loop:
            raise CliError(f"--loop {args.loop}: controller {loaded.name} closes the {tunable_loop(loaded)} loop; "
                           f"expected --loop {tunable_loop(loaded)} or both")
    if args.out is not None:
        out = output_file(args.out, "--out")
    else:
        out = inside(output_dir(Path("runs/tune"), "the default output runs/tune"),
                     f"{safe_name(car.name)}-{args.rule}-{safe_name(loaded.name)}.toml")
    speed = sim.car_speed_mps(car, args.speed_kph / 3.6)
    point = steady_cornering(car, speed, args.ay_g * sim.G_MPS2)
    try:
        tuned = tune_controller(loaded, car, config, args.rule, detune=args.detune, point=point)
    except NoUltimateGain as exc:
        raise NoUltimateGain(f"controller {loaded.name}: {exc}") from None
    r, g = tuned.result, tuned.result.gains
    unit = "N·m per unit LTR" if r.loop == "ltr" else "N·m/rad"
    print(f"{car.name}: controller {loaded.name} ({loaded.source.origin}), {r.loop} loop at "
          f"{point.speed_mps * 3.6:.2f} km/h, a_y = {point.ay_mps2 / sim.G_MPS2:.3f} g; rule {args.rule}, "
          f"detune x{args.detune:g}")
    print(f"  K_u = {r.ultimate_gain:.5g} {unit}, T_u = {r.ultimate_period_s:.4g} s -> K_p = {g.kp:.4g}, "
          f"K_i = {g.ki:.4g}, K_d = {g.kd:.4g}")
    output_dir(out.parent, "--out", create=True)
    out.write_text(f"# rig tune --car {args.car} --controller {args.controller} --rule {args.rule} --detune "
                   f"{args.detune:g} (at {args.speed_kph:g} km/h full-scale equivalent, {args.ay_g:g} g)\n"
                   + tomli_w.dumps(tuned.settings))
    out.with_suffix(".json").write_text(jsonio.dumps(
        {"car": car.name, "rule": args.rule, "detune": args.detune, "speed_mps": point.speed_mps,
         "ay_mps2": point.ay_mps2, "steer_rad": point.steer_rad, "controller_source": loaded.source.as_dict(),
         "loops": {r.loop: {"ultimate_gain": r.ultimate_gain, "ultimate_period_s": r.ultimate_period_s,
                            "kp": g.kp, "ki": g.ki, "kd": g.kd, "unit": unit}}, "settings": tuned.settings}))
    print(f"wrote {out} and {out.with_suffix('.json')} (use with: rig sil --controller {args.controller} "
          f"--controller-config {out})")
    return 0


def config_to_toml(config) -> str:
    """A controller config as the TOML that load_config reads back (degrees at the edge)."""
    def section(obj, degrees=()):
        d = dataclasses.asdict(obj)
        for field, key in degrees:
            d[key] = math.degrees(d.pop(field))
        return {k: v for k, v in d.items() if not (isinstance(v, float) and math.isinf(v))}
    return tomli_w.dumps({
        "reference_car": config.reference_car, "rate_hz": config.rate_hz,
        "pid_ltr": section(config.pid_ltr),
        "pid_roll": section(config.pid_roll, [("threshold", "threshold_deg")]),
        "fuzzy": section(config.fuzzy, [("roll_ref_rad", "roll_ref_deg"), ("roll_norm_rad", "roll_norm_deg"),
                                        ("roll_rate_norm_radps", "roll_rate_norm_dps")]),
        "allocation": section(config.allocation), "estimator": section(config.estimator)})
