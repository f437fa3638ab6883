"""The firmware core and the STM32F405 example port build for Cortex-M4 with Debian's gcc-arm-none-eabi.

-Wall -Wextra -Werror -Os; prints arm-none-eabi-size (flash = text + data, RAM = data + bss including the
2 KiB stack reserve) and checks that no soft-float routine is linked: the core uses no floating point.
CI installs the toolchain (firmware_proto/c/board/install-deps, from .ci/run); elsewhere the test skips.
"""
from __future__ import annotations

import shutil
import subprocess

import pytest
from repo_paths import REPO

BOARD = REPO / "firmware_proto" / "c" / "board" / "stm32f4"
TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm", "make")
missing = [t for t in TOOLS if shutil.which(t) is None]
pytestmark = [pytest.mark.slow,  # a cross-compile of the board port
              pytest.mark.skipif(bool(missing),
                                 reason=f"no {', '.join(missing)} (firmware_proto/c/board/install-deps)")]
FLASH_BUDGET = 16 * 1024  # bytes: the core, codec and port fit in the smallest STM32F4's 128 KiB many times over
RAM_BUDGET = 8 * 1024


def test_stm32f4_port_builds_and_fits(tmp_path):
    done = subprocess.run(["make", "-s", "-C", str(BOARD), f"OUT={tmp_path}", "size"], capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    elf = tmp_path / "car_fw_stm32f4.elf"
    text, data, bss = (int(v) for v in done.stdout.strip().splitlines()[-1].split()[:3])
    print(f"\nSTM32F405 build (-Os, Cortex-M4): flash {text + data} B, RAM {data + bss} B "
          f"(text {text}, data {data}, bss {bss})")
    assert 0 < text + data < FLASH_BUDGET and data + bss < RAM_BUDGET
    symbols = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True, check=True).stdout
    float_routines = [line.split()[-1] for line in symbols.splitlines()
                      if line.split()[-1].startswith(("__aeabi_d", "__aeabi_f", "__aeabi_i2d", "__aeabi_ui2d"))]
    assert float_routines == [], f"soft-float routines linked: {float_routines}"
    assert " car_fw_step" in symbols and " CAN1_RX0_IRQHandler" in symbols


QEMU_TICK = BOARD.parent / "qemu_tick"


@pytest.mark.skipif(shutil.which("qemu-system-arm") is None, reason="no qemu-system-arm (firmware_proto/c/board/"
                                                                    "install-deps)")
def test_instructions_per_tick_on_an_emulated_cortex_m4(tmp_path):
    """car_fw_step's instruction count per tick (qemu -icount: SysTick counts instructions, calibrated)."""
    done = subprocess.run(["make", "-s", "-C", str(QEMU_TICK), f"OUT={tmp_path}", "run"], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = dict(line.split(": ", 1) for line in done.stdout.splitlines() if ": " in line)
    print("\n" + done.stdout)
    calibration = int(lines["calibration"].split(" = ")[1].split()[0])
    assert 2000 * 25.6 <= calibration <= 2000 * 25.6 + 200  # 25 MHz SysTick at 2^10 ns per instruction
    assert done.stdout.count("state 3,") == 1  # the scripted rig's silence ended in FAILSAFE
    insns = {key: int(lines[key].split()[0]) for key in lines if key.startswith("tick ")}
    burst = insns["tick burst (k=200, 16 frames in, every due frame out)"]
    typical = insns["tick typical (k=151, BRAKE_CMD in, IMU_ACCEL and IMU_GYRO out)"]
    worst = int(lines["tick worst"].split()[0])
    assert 0 < typical < burst <= worst
    assert worst < 42_000  # a quarter of the 1 ms tick at 168 MHz, even at 1 instruction per cycle
