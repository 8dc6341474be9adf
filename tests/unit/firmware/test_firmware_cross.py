"""The cross build: ``make -C firmware firmware`` makes the STM32G474 image (.elf and .bin)
with arm-none-eabi-gcc (installed by ``make firmware-tools``, which ``make test`` runs), with
-Wall -Wextra -Werror, no libc, and prints its sizes and the cycle budget per sample."""

from __future__ import annotations

import os
import re
import subprocess

from hil_sim import cboard as C


def test_stm32g474_image_builds_fits_and_reports_its_budget():
    r = subprocess.run(["make", "-B", "-s", "-C", C.FIRMWARE_DIR, "firmware"], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, f"make -C firmware firmware: {r.stderr}{r.stdout}"
    print(r.stdout)
    m = re.search(r"^\s*(\d+)\s+(\d+)\s+(\d+)\s+\d+\s+\w+\s+\S*ambalance-g474\.elf", r.stdout, re.M)
    assert m, r.stdout
    text, data, bss = map(int, m.groups())
    assert text + data < 512 * 1024                   # flash
    assert data + bss + 4096 < 96 * 1024              # SRAM1 + SRAM2, with a 4 KiB stack
    b = os.path.join(C.FIRMWARE_DIR, "build", "ambalance-g474.bin")
    assert os.path.getsize(b) == text + data
    with open(b, "rb") as f:
        sp, reset = int.from_bytes(f.read(4), "little"), int.from_bytes(f.read(4), "little")
    assert sp == 0x20000000 + 96 * 1024 and 0x08000000 < reset < 0x08000000 + text and reset & 1
    assert "2 kHz 85000 cycles" in r.stdout and "20 kHz 8500 cycles" in r.stdout
    assert "warning" not in r.stderr.lower()
