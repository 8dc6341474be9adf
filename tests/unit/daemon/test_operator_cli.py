"""The three command lines as an operator types them (issue 11): ``--version`` on each,
progress on a terminal (a real pty) and nothing extra when piped or ``--json``, and the small
honesty fixes of ``ambctl`` and ``amb-hil frf``.  The daemon-side items (lockstep, enable at
0 rpm, ``set taps``, ``ambd``'s start-up lines) are in test_daemon_ux.py."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from _pty import run_on_pty

ROOT = Path(__file__).resolve().parents[3]
BIN = Path(sys.executable).parent
ENV = dict(os.environ, NUMBA_CACHE_DIR=os.environ.get("NUMBA_CACHE_DIR",
                                                      str(ROOT / ".numba-cache")))


def _exe(name: str) -> list[str]:
    p = BIN / name
    assert p.exists(), f"{p}: the console script is not installed (pip install -e .)"
    return [str(p)]


def _metadata_version() -> str:
    from importlib import metadata
    return metadata.version("ambalance")


@pytest.mark.parametrize("prog", ["ambd", "ambctl", "amb-hil"])
def test_each_cli_prints_its_version(prog):
    r = subprocess.run(_exe(prog) + ["--version"], capture_output=True, text=True, timeout=120,
                       env=ENV)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"{prog} {_metadata_version()}"


def test_the_daemon_reports_the_package_version_not_a_copy_of_it():
    """The daemon's ``version`` reply comes from the package metadata: with the metadata
    saying 9.9.9 (patched before the import), so does the supervisor."""
    probe = ("import importlib.metadata as m; real = m.version; "
             "m.version = lambda d: '9.9.9' if d == 'ambalance' else real(d); "
             "from daemon import api; print(api.VERSION)")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                       timeout=120, env=ENV, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "9.9.9"


def test_ambctl_version_without_a_daemon_still_prints_its_own(tmp_path):
    sock = str(tmp_path / "none.sock")
    r = subprocess.run(_exe("ambctl") + ["--socket", sock, "version"], capture_output=True,
                       text=True, timeout=60, env=ENV)
    assert r.returncode == 3
    assert r.stdout.strip() == f"ambctl {_metadata_version()}"
    assert sock in r.stderr and "no such socket" in r.stderr
    r = subprocess.run(_exe("ambctl") + ["--socket", sock, "version", "--json"],
                       capture_output=True, text=True, timeout=60, env=ENV)
    v = json.loads(r.stdout)
    assert r.returncode == 3 and v["ambctl"] == _metadata_version() and v["daemon"] is None


def test_ambctl_checks_identify_wait_locally(tmp_path):
    r = subprocess.run(_exe("ambctl") + ["--socket", str(tmp_path / "x.sock"), "identify",
                                         "--wait", "-5"], capture_output=True, text=True,
                       timeout=60, env=ENV)
    assert r.returncode == 2 and "--wait" in r.stderr and "-5" in r.stderr, r.stderr


def test_ambctl_names_a_regular_file_given_as_socket(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("not a socket\n")
    r = subprocess.run(_exe("ambctl") + ["--socket", str(f), "status"], capture_output=True,
                       text=True, timeout=60, env=ENV)
    assert r.returncode == 3
    assert "a regular file, not a socket" in r.stderr and "stale" not in r.stderr, r.stderr
    # a real stale socket is still called one
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()
    r = subprocess.run(_exe("ambctl") + ["--socket", str(stale), "status"], capture_output=True,
                       text=True, timeout=60, env=ENV)
    assert r.returncode == 3 and "stale socket" in r.stderr, r.stderr


FRF = ["frf", "--input", "1x", "--output", "1x", "--points", "6", "--fmin", "100", "--fmax",
       "1000"]


def test_frf_progress_on_a_terminal():
    rc, text = run_on_pty(_exe("amb-hil") + FRF, timeout=600, env=ENV)
    print(text)
    assert rc == 0
    assert "compiling the plant model" in text
    assert re.search(r"plant model ready in \d+\.\d s", text)
    # the bar: done/total with an ETA, redrawn in place, and gone at the end
    assert re.search(r"frf \[[#.]+\] +\d/6 frequencies", text)
    assert "ETA" in text and "\r" in text
    assert re.search(r"6 frequencies in \d+\.\d s", text)
    assert "990" in text and "Nyquist" in text


def test_frf_prints_nothing_extra_when_piped_or_json():
    r = subprocess.run(_exe("amb-hil") + FRF, capture_output=True, text=True, timeout=600, env=ENV)
    assert r.returncode == 0
    assert "ETA" not in r.stderr and "compiling" not in r.stderr and "\r" not in r.stderr
    # the one thing said on stderr: the top point is not the --fmax asked for
    assert r.stderr.strip().splitlines() == [
        "amb-hil frf: note: --fmax 1000 Hz is at the Nyquist frequency, where a sine is sampled "
        "at its zeros; the top point is measured at 990 Hz (0.99 fs/2)"]
    assert r.stdout.splitlines()[-2].split()[0] == "990.00"
    rc, text = run_on_pty(_exe("amb-hil") + FRF[:-2] + ["--fmax", "900", "--json"], timeout=600,
                          env=ENV)
    assert rc == 0
    assert "ETA" not in text and "compiling" not in text and "note" not in text
    assert json.loads(text)["freq_hz"][-1] == pytest.approx(900.0)
