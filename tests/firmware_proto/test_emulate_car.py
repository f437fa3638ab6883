"""--emulate-car and [emulator]: the emulated car's own parameter set, apart from the rig's model car."""
import pytest

from rig.cli import CliError, build_parser, run_cmd


def _spec(tmp_path, *argv):
    args = build_parser().parse_args(["run", "--bus", "virtual:x", "--runs-dir", str(tmp_path), *argv])
    return run_cmd.build_spec(args)


def test_the_emulated_car_is_its_own_parameter_set(tmp_path):
    spec = _spec(tmp_path, "--car", "scale10", "--emulate-car", "scale10_asbuilt")
    assert spec.car.name == "scale10" and spec.car_source == "scale10"
    assert spec.driven_car.name == "scale10_asbuilt" and spec.driven_car_source == "scale10_asbuilt"
    assert _spec(tmp_path).driven_car is None  # without it: the model car (or a real car) is driven


def test_the_config_files_emulator_table_names_the_car(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[emulator]\ncar = "scale10_asbuilt"\n')
    assert _spec(tmp_path, "--config", str(cfg)).driven_car.name == "scale10_asbuilt"
    assert _spec(tmp_path, "--config", str(cfg), "--emulate-car", "suv").driven_car.name == "suv"  # the option wins
    cfg.write_text('[emulator]\nspeed = 3\n')
    with pytest.raises(CliError, match=r"\[emulator\] 'speed'"):
        _spec(tmp_path, "--config", str(cfg))
    with pytest.raises(CliError, match="unknown car preset 'nope'"):
        _spec(tmp_path, "--emulate-car", "nope")


def test_the_harness_records_the_driven_car_apart_from_the_model(tmp_path, monkeypatch):
    import dataclasses

    import sim
    from rig.hil import harness

    seen = {}

    def fake_run(spec, bus=None, stop=None):
        seen["spec"] = spec
        raise RuntimeError("stop here")

    class FakeCar:
        def __init__(self, *a, **k):
            seen["emulated"] = a[0].name

        def __enter__(self):
            return None

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(harness.session_mod, "run", fake_run)
    monkeypatch.setattr(harness, "emulated_car", FakeCar)
    spec = _spec(tmp_path, "--car", "scale10")
    with pytest.raises(RuntimeError, match="stop here"):
        harness.run_with_car(dataclasses.replace(spec, driven_car=sim.load_preset("scale10_asbuilt")), emulate=True,
                             car_mode="thread")
    assert seen["emulated"] == "scale10_asbuilt" and seen["spec"].emulated
    assert seen["spec"].driven_car.name == "scale10_asbuilt" and seen["spec"].car.name == "scale10"
    with pytest.raises(RuntimeError):
        harness.run_with_car(spec, emulate=True, car_mode="thread")  # no --emulate-car: the model car is emulated, and recorded so
    assert seen["emulated"] == "scale10" and seen["spec"].driven_car.name == "scale10"
