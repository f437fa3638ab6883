"""The generated C code: reproducible from the DBC, compiles with gcc, and agrees with the Python codec."""
from __future__ import annotations

import shutil
import subprocess
import sys
import zlib

import numpy as np
import pytest
from cantools.database.can.c_source import camel_to_snake_case

from firmware_proto import cfirmware, codegen
from firmware_proto.codec import Codec

CODEC = Codec()
GCC = shutil.which("gcc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not installed")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O1"]


def _app_signals(name):
    return [s for s in CODEC.db.get_message_by_name(name).signals if s.name not in ("crc", "counter")]


def _vectors(name, count=25):
    """Physical values inside the limits: the limits, zero, half-LSB points, and seeded random values."""
    sigs = _app_signals(name)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    rows = [{s.name: s.minimum for s in sigs}, {s.name: s.maximum for s in sigs},
            {s.name: min(max(0.0, s.minimum), s.maximum) for s in sigs}]
    for k in (0.5, 2.5, 4.5, -2.5):  # between two raw values: truncation, half-even and half-away differ
        rows.append({s.name: min(max(k * s.scale, s.minimum), s.maximum - s.scale) for s in sigs})
    while len(rows) < count:
        rows.append({s.name: float(rng.uniform(s.minimum, s.maximum)) for s in sigs})
    return rows


def _harness(cases) -> str:
    """C source: for each case pack+protect the physical values, and unpack+check the Python bytes."""
    lines = ['#include <stdio.h>', '#include "car.h"', '#include "car_e2e.h"', "",
             "static void hex(int i, const uint8_t *b, int n) {",
             '    printf("E %d ", i); for (int k = 0; k < n; k++) printf("%02x", b[k]); printf("\\n");', "}",
             "", "int main(void) {"]
    for i, (name, counter, values, py_bytes) in enumerate(cases):
        msg = camel_to_snake_case(name)
        prefix = f"car_{msg}"
        ids = f"CAR_{name}_E2E_DATA_ID"
        lines.append("    {")
        lines.append(f"        struct {prefix}_t m; uint8_t b[8] = {{0}}; int n;")
        lines.append(f"        {prefix}_init(&m);")
        lines.append(f"        m.counter = {prefix}_counter_encode({counter}.0);")
        for sig, value in values.items():
            lines.append(f"        m.{camel_to_snake_case(sig)} = {prefix}_{camel_to_snake_case(sig)}_encode({value!r});")
        lines.append(f"        n = {prefix}_pack(b, &m, sizeof(b));")
        lines.append(f"        if (n < 0 || car_e2e_protect(b, (size_t)n, {ids}) != 0) return 1;")
        lines.append(f"        hex({i}, b, n);")
        data = ", ".join(f"0x{x:02x}" for x in py_bytes)
        lines.append(f"        const uint8_t p[] = {{{data}}}; struct {prefix}_t d;")
        lines.append(f"        if ({prefix}_unpack(&d, p, sizeof(p)) != 0) return 2;")
        lines.append(f'        printf("D {i} %d %d", car_e2e_crc_ok(p, sizeof(p), {ids}), (int)d.counter);')
        for sig in values:
            s = camel_to_snake_case(sig)
            lines.append(f'        printf(" %.17g", {prefix}_{s}_decode(d.{s}));')
        lines.append('        printf("\\n");')
        lines.append("    }")
    lines += ["    return 0;", "}", ""]
    return "\n".join(lines)


def test_committed_c_matches_the_dbc():
    assert codegen.stale_sources() == [], "run: python -m firmware_proto.codegen"


@pytest.mark.slow
def test_one_command_regenerates_identical_files(tmp_path):
    for out in (tmp_path / "a", tmp_path / "b"):
        done = subprocess.run([sys.executable, "-m", "firmware_proto.codegen", "--out", str(out)],
                              capture_output=True, text=True, check=True)
        assert "wrote" in done.stdout
    for name in codegen.generate_sources():
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        assert (tmp_path / "a" / name).read_bytes() == (codegen.C_DIR / name).read_bytes()
    (tmp_path / "a" / "car.c").write_text("stale")
    check = subprocess.run([sys.executable, "-m", "firmware_proto.codegen", "--out", str(tmp_path / "a"),
                            "--check"], capture_output=True, text=True)
    assert check.returncode == 1 and "car.c" in check.stderr


def test_generated_code_uses_rounding():
    assert "round(value / 0.001)" in codegen.generate_sources()["car.c"]


@pytest.mark.slow
@needs_gcc
def test_c_compiles_and_agrees_with_python(tmp_path):
    cases = []
    for spec in CODEC.specs:
        for k, values in enumerate(_vectors(spec.name)):
            counter = (3 * k + 1) % 16
            py = CODEC.encode(spec.name, values, counter)
            cases.append((spec.name, counter, values, bytes(py.data)))
    (tmp_path / "harness.c").write_text(_harness(cases))
    exe = tmp_path / "harness"
    c_dir = codegen.C_DIR
    subprocess.run([GCC, *CFLAGS, "-I", str(c_dir), str(c_dir / "car.c"), str(c_dir / "car_e2e.c"),
                    str(tmp_path / "harness.c"), "-o", str(exe), "-lm"], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.splitlines()
    encoded = {int(line.split()[1]): bytes.fromhex(line.split()[2]) for line in out if line.startswith("E ")}
    decoded = {int(line.split()[1]): line.split()[2:] for line in out if line.startswith("D ")}
    assert len(encoded) == len(decoded) == len(cases)
    for i, (name, counter, values, py_bytes) in enumerate(cases):
        assert encoded[i] == py_bytes, f"{name} case {i}: C {encoded[i].hex()} Python {py_bytes.hex()}"
        crc_ok, c_counter, *c_values = decoded[i]
        assert crc_ok == "1" and int(c_counter) == counter
        py_values = CODEC.decode(CODEC.encode(name, values, counter)).values
        for sig, c_value in zip(values, c_values):
            assert float(c_value) == py_values[sig], f"{name}.{sig} case {i}"


@needs_gcc
def test_c_crc_rejects_a_corrupted_frame(tmp_path):
    msg = CODEC.encode("BRAKE_CMD", {**{f"brake_duty_{w}": 0.5 for w in ("fl", "fr", "rl", "rr")}, "challenge": 7}, 2)
    good = ", ".join(f"0x{x:02x}" for x in msg.data)
    bad_data = bytearray(msg.data)
    bad_data[4] ^= 0x01
    bad = ", ".join(f"0x{x:02x}" for x in bad_data)
    (tmp_path / "t.c").write_text(
        '#include <stdio.h>\n#include "car_e2e.h"\nint main(void) {\n'
        f"    const uint8_t g[] = {{{good}}}; const uint8_t b[] = {{{bad}}};\n"
        '    printf("%d %d %d\\n", car_e2e_crc_ok(g, sizeof(g), CAR_BRAKE_CMD_E2E_DATA_ID),\n'
        "           car_e2e_crc_ok(b, sizeof(b), CAR_BRAKE_CMD_E2E_DATA_ID),\n"
        "           car_e2e_crc_ok(g, sizeof(g), CAR_IMU_GYRO_E2E_DATA_ID));\n    return 0;\n}\n")
    c_dir = codegen.C_DIR
    subprocess.run([GCC, *CFLAGS, "-I", str(c_dir), str(c_dir / "car_e2e.c"), str(tmp_path / "t.c"), "-o",
                    str(tmp_path / "t")], check=True, capture_output=True)
    assert subprocess.run([str(tmp_path / "t")], capture_output=True, text=True).stdout.split() == ["1", "0", "0"]


@pytest.mark.slow
@needs_gcc
def test_c_receive_machine_agrees_with_python(tmp_path):
    """car_e2e_check and the C supervision state machine against firmware_proto.e2e, on generated sequences."""
    from firmware_proto import e2e
    from firmware_proto.e2e import Supervision, SupervisionConfig

    rng = np.random.default_rng(17)
    spec = CODEC.spec("BRAKE_CMD")
    frames = []
    counter = 0
    for _ in range(1500):
        kind = rng.choice(["good", "good", "good", "repeat", "jump", "crc", "short"])
        if kind == "good":
            counter = (counter + 1) % 16
        elif kind == "jump":
            counter = (counter + int(rng.integers(2, 16))) % 16
        msg = CODEC.encode("BRAKE_CMD", {**{f"brake_duty_{w}": 0.5 for w in ("fl", "fr", "rl", "rr")}, "challenge": 7}, counter)
        data = bytearray(msg.data)
        if kind == "crc":
            data[3] ^= 0x08
        frames.append(bytes(data[:5]) if kind == "short" else bytes(data))
    configs = [SupervisionConfig(), SupervisionConfig(max_delta_counter=3, window_size=8, min_ok_init=3,
                                                      max_error_init=1, max_error_valid=3, min_ok_invalid=4,
                                                      max_error_invalid=1)]
    lines = ['#include <stdio.h>', '#include "car_e2e.h"', "int main(void) {", "    uint8_t f[8];"]
    for ci, c in enumerate(configs):
        lines += [f"    {{ car_e2e_sm_config_t c = {{{c.window_size}, {c.min_ok_init}, {c.max_error_init}, "
                  f"{c.max_error_valid}, {c.min_ok_invalid}, {c.max_error_invalid}}}; car_e2e_sm_t sm; "
                  f"uint8_t ref = CAR_E2E_NO_REFERENCE; car_e2e_sm_reset(&sm);"]
        for data in frames:
            init = ", ".join(f"0x{b:02x}" for b in data)
            lines.append(f"      {{ const uint8_t p[] = {{{init}}}; car_e2e_status_t s = car_e2e_check(p, sizeof(p), "
                         f"{spec.length}, CAR_BRAKE_CMD_E2E_DATA_ID, {c.max_delta_counter}, &ref); "
                         f'printf("{ci} %d %d\\n", (int)s, (int)car_e2e_sm_add(&sm, &c, s)); }}')
        lines.append("    }")
    lines += ["    (void)f;", "    return 0;", "}", ""]
    (tmp_path / "m.c").write_text("\n".join(lines))
    c_dir = cfirmware.C_DIR  # the core's sources (a mutated copy under $RIG_FIRMWARE_C_DIR)
    subprocess.run([GCC, *CFLAGS, "-I", str(c_dir), str(c_dir / "car_e2e.c"), str(tmp_path / "m.c"), "-o",
                    str(tmp_path / "m")], check=True, capture_output=True, text=True)
    out = subprocess.run([str(tmp_path / "m")], check=True, capture_output=True, text=True).stdout.split("\n")
    got = [tuple(map(int, line.split())) for line in out if line]
    want = []
    for ci, c in enumerate(configs):
        sm, ref = Supervision(c), e2e.NO_REFERENCE
        for data in frames:
            if len(data) != spec.length or not e2e.crc_ok(data, spec.data_id):
                status = e2e.Status.ERROR
            else:
                status = e2e.counter_status(ref, e2e.counter(data), c.max_delta_counter)
                if status != e2e.Status.REPEATED:
                    ref = e2e.counter(data)
            want.append((ci, int(status), int(sm.add(status))))
    # the first difference, not `got == want`: pytest's explanation of two unequal 3,000-row lists is a difflib
    # diff that ran past 300 s under CI=true (pytest shows full diffs on CI)
    first = next((i for i, (g, w) in enumerate(zip(got, want)) if g != w), None)
    assert first is None and len(got) == len(want), \
        (f"C and Python part at row {first} (config, status, state): C {got[first]}, Python {want[first]}"
         if first is not None else f"C printed {len(got)} rows, Python made {len(want)}")
    assert {s for _, s, _ in want} >= {0, 2, 3, 5} and {st for *_, st in want} >= {1, 2, 3}
