"""Bounded automatic recovery from latched axis faults (``safety.auto_reset``), the finite
``saturation_fault_s`` default, the status attenuation baseline, and the state-directory
default of the identified secondary path — through the real supervisor and its spawn'd hard loop
on the embedded simulated rig (lockstep: deterministic, as fast as the loop runs).

The displacement fault is a real one: a driver that, at scheduled ticks, writes 0 V instead of
the loop's command for a few periods — the board output dropping out, as a watchdog trip or a
starved link does — kicks the balanced rotor past the 145 µm guard (docs/safety.md).
"""

from __future__ import annotations

import os
import time

import pytest

from daemon.config import build_config, default_state_dir
from daemon.errors import ConfigError

AXES = ("1x", "1y", "2x", "2y")

# tens of seconds of plant time in lockstep: seconds with the jitted plant and bank, far too long
# interpreted: @pytest.mark.needs_jit (conftest.py)


# ------------------------------------------------------------------------------------------
# a driver that drops the board output for a few ticks on a schedule (built in the loop process)
# ------------------------------------------------------------------------------------------

def kick_driver(**kw):
    """The sim driver whose written command is replaced by 0 V on all four axes for
    ``KICK_TICKS`` writes starting at each write index in ``KICK_AT`` (comma list)."""
    import numpy as np

    from hil_sim.simdriver import SimDriver

    class Kick(SimDriver):
        def __init__(self, **k):
            super().__init__(**k)
            self.n_writes = 0
            self.kick_at = [int(x) for x in os.environ["KICK_AT"].split(",") if x]
            self.kick_ticks = int(os.environ["KICK_TICKS"])
            self.silent_at = int(os.environ.get("SILENT_AT", "-1"))     # after this write ...
            self.silent_reads = int(os.environ.get("SILENT_READS", "0"))  # ... this many reads
            self.n_silent = 0
            self.zero = np.zeros(4)

        def read_block(self, block, timeout_s):
            if 0 <= self.silent_at <= self.n_writes and self.n_silent < self.silent_reads:
                self.n_silent += 1          # the board fell silent: a read timeout each time
                time.sleep(timeout_s)
                return 0
            return super().read_block(block, timeout_s)

        def write(self, cmd, *more, **kw):
            n = self.n_writes
            self.n_writes += 1
            if any(k <= n < k + self.kick_ticks for k in self.kick_at):
                # the output drops to 0 V (and so does anything sent along to stand in for it:
                # the predictions and the rotation; the lead stays what it was)
                more = tuple(np.zeros_like(np.asarray(x, dtype=float)) if i < 2 else x
                             for i, x in enumerate(more))
                return super().write(self.zero, *more, **kw)
            return super().write(cmd, *more, **kw)

    return Kick(**kw)


class _Log:
    """Stands in for the supervisor's structlog logger: keeps (level, event, fields)."""

    def __init__(self):
        self.lines = []

    def _add(self, level, event, **kw):
        self.lines.append((level, event, kw))

    def info(self, event, **kw):
        self._add("info", event, **kw)

    def warning(self, event, **kw):
        self._add("warning", event, **kw)

    def error(self, event, **kw):
        self._add("error", event, **kw)

    def debug(self, event, **kw):
        self._add("debug", event, **kw)

    def events(self, name, axis=None):
        return [kw | {"level": lv} for lv, ev, kw in self.lines
                if ev == name and (axis is None or kw.get("axis") == axis)]


def _supervisor(monkeypatch, safety=None, axes=None, **env):
    from daemon import monitor, params
    from daemon import supervisor as S
    for k, v in env.items():
        monkeypatch.setenv(k, str(v))
    rec = _Log()
    for part in (S, monitor, params):     # faults and auto-resets; the resets they make
        monkeypatch.setattr(part, "log", rec)
    cfg = build_config({"loop": {"mlockall": False, "priority": 0},
                        "driver": {"sim": {"mode": "lockstep"}},
                        "safety": safety or {},
                        "axes": axes or {"default": {"enabled": True}}})
    sup = S.Supervisor(cfg, serve_control=False, driver_factory="test_auto_reset:kick_driver")
    return sup, rec


def _run_until(sup, t_end, wall_s=90.0, every=None):
    """Poll status until the plant time passes t_end; returns the (t, status) samples."""
    out = []
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        st = sup.api.status()
        if st["t"] is not None:
            out.append((st["t"], st, time.monotonic()))
            if every:
                every(st)
            if st["t"] >= t_end:
                return out
        time.sleep(0.003)
    pytest.fail(f"the plant did not reach t = {t_end} s within {wall_s} s (at {out[-1][0] if out else None})")


@pytest.mark.slow
@pytest.mark.needs_jit
# realtime: the lockstep loop runs as fast as it can while the supervisor decides on the wall
# clock, so "reset within 0.2 s of loop time after after_s" holds only with a core to itself
# (beside another xdist worker, CI saw the reset 1.78 s of loop time after the latch)
@pytest.mark.realtime
def test_displacement_fault_is_reset_automatically_then_the_budget_runs_out(monkeypatch):
    """Three 3 ms output drop-outs 6 s apart kick the balanced rotor past the displacement guard
    (a real latch, on bearing 1).  With max_resets 2: the first two latches are reset by the
    supervisor 1 s (loop time) later and the axis re-converges; the third stays latched with
    an `auto_reset_exhausted` error line."""
    # raw μ: with the convergence schedule (the default) the mass-shed detector takes the
    # drop-out's swing for an imbalance change, an event whose widened guard it stays inside
    sup, log = _supervisor(monkeypatch, {"auto_reset": {"max_resets": 2, "after_s": 1.0,
                                                        "window_s": 600.0}},
                           axes={"default": {"enabled": True, "converge_s": 0.0}},
                           KICK_AT="8000,20000,32000", KICK_TICKS=6)
    try:
        sup.start()
        trace = _run_until(sup, 19.5)
        final = sup.api.status()
    finally:
        sup.request_stop()
        sup.shutdown()
        sup.close()
    faults = log.events("axis_fault", "1x")
    print("1x faults:", [(f["fault"], f["t"]) for f in faults])
    latches = [f for f in faults if f["fault"] == "displacement_limit"]
    assert len(latches) == 3, faults                 # one per kick: the kick is real
    assert [round(f["t"]) for f in latches] == [4, 10, 16]
    resets = log.events("axis_auto_reset", "1x")
    print("1x auto resets:", resets)
    assert [r["attempt"] for r in resets] == [1, 2] and all(r["of"] == 2 for r in resets)
    assert all(r["level"] == "warning" and r["fault"] == "displacement_limit" for r in resets)
    for latch, r in zip(latches, resets):
        # after_s of loop time after the latch (the correction faded out), not before
        assert 1.0 <= r["t"] - latch["t"] < 1.2, (latch, r)
    # the same path as `ambctl reset 1x`: the supervisor's reset, logged as such
    assert sum(1 for lv, ev, kw in log.lines if ev == "reset" and kw["axes"] == ["1x"]) == 2
    # while latched and waiting, the correction is zero (faded), and the status says pending
    waiting = [st for t, st, _ in trace if latches[0]["t"] + 0.2 < t < resets[0]["t"] - 0.01]
    assert waiting and all(st["axes"]["1x"]["correction_v"] == 0.0 for st in waiting)
    assert all(st["safety"]["auto_reset"]["axes"]["1x"]["pending"] == "displacement_limit"
               for st in waiting)
    # re-converged between the kicks: locked again with the runout back down
    for r, nxt in zip(resets, latches[1:]):
        between = [st["axes"]["1x"] for t, st, _ in trace if r["t"] + 0.1 < t < nxt["t"] - 0.01]
        locked = [ax for ax in between if ax["state"] == "locked"]
        assert locked, [ax["state"] for ax in between][-5:]
        print("1x runout when re-locked (um):", locked[-1]["runout_um"])
        assert locked[-1]["runout_um"] < 5.0          # 75 um uncorrected at bearing 1
        assert locked[-1]["fault"] is None
    # the third latch stays: exhausted, logged once, counted, visible in status
    ex = log.events("auto_reset_exhausted", "1x")
    assert len(ex) == 1 and ex[0]["level"] == "error", ex
    assert ex[0]["fault"] == "displacement_limit" and ex[0]["count"] == 2
    assert ex[0]["window_s"] == 600.0
    a = final["safety"]["auto_reset"]["axes"]["1x"]
    print("status.safety.auto_reset:", final["safety"]["auto_reset"])
    assert a["auto_resets"] == 2 and a["in_window"] == 2 and a["exhausted"] is True
    assert a["pending"] is None and a["last"]["fault"] == "displacement_limit"
    assert final["axes"]["1x"]["fault"] == "displacement_limit"
    assert final["axes"]["1x"]["state"] == "faulted" and final["axes"]["1x"]["correction_v"] == 0.0
    assert final["t"] > latches[2]["t"] + 3.0      # well past after_s: it really stayed


@pytest.mark.slow
@pytest.mark.needs_jit
def test_no_auto_reset_of_a_disabled_axis_nor_during_a_safe_state(monkeypatch):
    """One kick; the operator disables 1x while its fault waits; the board then falls silent
    (samples_lost) for 0.5 s of wall time (5 read timeouts of 0.1 s).  1x is never reset automatically; the other
    latched axes are, but only after the samples are back."""
    # raw μ, as the displacement test above: the kick must latch
    sup, log = _supervisor(monkeypatch, {"auto_reset": {"after_s": 2.0}},
                           axes={"default": {"enabled": True, "converge_s": 0.0}},
                           KICK_AT="8000", KICK_TICKS=6, SILENT_AT=8300, SILENT_READS=5)
    seen = {"disabled": False, "safe_wall": []}

    def watch(st):
        if st["axes"]["1x"]["fault"] == "displacement_limit" and not seen["disabled"]:
            sup.api.disable(["1x"], {"uid": 0, "pid": os.getpid()})
            seen["disabled"] = True
        if st["state"] == "safe":
            seen["safe_wall"].append(time.monotonic())

    try:
        sup.start()
        trace = _run_until(sup, 10.0, every=watch)
        final = sup.api.status()
    finally:
        sup.request_stop()
        sup.shutdown()
        sup.close()
    assert seen["disabled"]
    assert log.events("axis_auto_reset", "1x") == []
    assert final["safety"]["auto_reset"]["axes"]["1x"]["auto_resets"] == 0
    assert final["axes"]["1x"]["enabled"] is False
    # the axes the kick latched with a fault that is reset automatically (not the tach_lost
    # every axis enabled from tick 0 shows before the tach locks; which of the other axes the
    # kick latches depends on where each one's correction stood)
    others = [a for a in AXES[1:] if any(e["fault"] in ("displacement_limit", "error_growth")
                                         for e in log.events("axis_fault", a))]
    assert others, "the kick latched no other axis"
    assert seen["safe_wall"], "the silence never showed as a safe state"
    safe_end = max(seen["safe_wall"])
    for a in others:
        r = log.events("axis_auto_reset", a)
        assert len(r) == 1, (a, r)
        # reset when its record time says so, and only once the samples were back
        walls = [w for t, st, w in trace if st["safety"]["auto_reset"]["axes"][a]["auto_resets"]]
        assert walls and min(walls) > safe_end, a
        assert final["safety"]["auto_reset"]["axes"][a]["auto_resets"] == 1


@pytest.mark.slow
@pytest.mark.needs_jit
def test_attenuation_reference_when_enabled_before_the_demodulator_settled(monkeypatch):
    """Axes enabled from the first tick (the config's `enabled: true`; like `--enable-at 0.3`):
    the record's 1× runout was still ~0 then.  attenuation_db is nevertheless reported once
    converged, against the uncorrected runout estimated from the path model, and that estimate
    agrees with the runout measured when the balancer is switched off again."""
    import math
    sup, log = _supervisor(monkeypatch, KICK_AT="", KICK_TICKS=0)
    try:
        sup.start()
        _run_until(sup, 6.0)
        conv = sup.api.status()
        sup.api.disable(None, {"uid": 0, "pid": os.getpid()})
        t_off = sup.api.status()["t"]
        _run_until(sup, t_off + 1.5)
        off = sup.api.status()
    finally:
        sup.request_stop()
        sup.shutdown()
        sup.close()
    for a in AXES:
        ax = conv["axes"][a]
        print(a, ax["state"], ax["runout_um"], ax["attenuation_db"], ax["attenuation_ref"])
        assert ax["state"] == "locked" and ax["fault"] is None
        ref = ax["attenuation_ref"]
        assert ref is not None and ref["source"] == "model"
        assert ax["attenuation_db"] is not None and ax["attenuation_db"] > 30.0
        # the same ratio as the two runouts status shows (µm vs V: eq. 7's cubic term, < 0.5 dB;
        # plus the rounding of runout_um to 1 nm)
        r = ax["runout_um"]
        tol = 0.5 + 20 * math.log10((r + 0.0005) / r)
        assert ax["attenuation_db"] == pytest.approx(20 * math.log10(ref["runout_um"] / r),
                                                     abs=tol)
    # uncorrected: the paper imbalance's runout (75 µm at bearing 1, ~51 µm at bearing 2)
    assert 60.0 < conv["axes"]["1x"]["attenuation_ref"]["runout_um"] < 90.0
    assert 40.0 < conv["axes"]["2x"]["attenuation_ref"]["runout_um"] < 62.0
    # switched off: measured with no correction on any axis, the model estimate within 10 %
    ref = off["axes"]["1x"]["attenuation_ref"]
    print("1x measured with the correction off:", ref, "runout", off["axes"]["1x"]["runout_um"])
    assert ref["source"] == "measured"
    assert ref["runout_um"] == pytest.approx(off["axes"]["1x"]["runout_um"], rel=0.05)
    assert ref["runout_um"] == pytest.approx(conv["axes"]["1x"]["attenuation_ref"]["runout_um"],
                                             rel=0.10)
    assert off["axes"]["1x"]["attenuation_db"] is None       # disabled: no attenuation shown


# ------------------------------------------------------------------------------------------
# saturation_fault_s: a finite default
# ------------------------------------------------------------------------------------------

def test_saturation_fault_default_is_the_documented_finite_one():
    from pathlib import Path
    cfg = build_config({})
    assert cfg.safety.saturation_fault_s == 10.0
    safety_md = (Path(__file__).resolve().parents[3] / "docs" / "safety.md").read_text()
    assert "`saturation_fault_s` (10 s by default" in safety_md
    assert build_config({"safety": {"saturation_fault_s": 0}}).safety.saturation_fault_s == 0.0
    with pytest.raises(ConfigError, match=r"safety.saturation_fault_s: got -1; expected a number"):
        build_config({"safety": {"saturation_fault_s": -1}})


def _saturate(monkeypatch, safety, t_end):
    """1x with a 0.1 V clamp against the paper imbalance (it needs ~1 V): saturated at once."""
    sup, log = _supervisor(monkeypatch, safety,
                           {"default": {"enabled": False}, "1x": {"enabled": True, "clamp_v": 0.1}},
                           KICK_AT="", KICK_TICKS=0)
    try:
        sup.start()
        trace = _run_until(sup, t_end)
    finally:
        sup.request_stop()
        sup.shutdown()
        sup.close()
    sat = [t for t, st, _ in trace if st["axes"]["1x"]["state"] == "saturated"]
    faults = [f for f in log.events("axis_fault", "1x") if f["fault"] != "tach_lost"]
    return trace, sat, faults


@pytest.mark.slow
@pytest.mark.needs_jit
def test_default_saturation_fault_latches_after_10s_at_the_clamp(monkeypatch):
    trace, sat, faults = _saturate(monkeypatch, None, 14.0)
    assert sat, "1x never saturated"
    print(f"1x saturated from t = {sat[0]:.3f} s; faults {faults}")
    assert [f["fault"] for f in faults] == ["saturation_timeout"]
    assert faults[0]["t"] - sat[0] == pytest.approx(10.0, abs=0.15)
    end = trace[-1][1]["axes"]["1x"]
    # not in auto_reset.faults: stays latched, correction faded out
    assert end["fault"] == "saturation_timeout" and end["correction_v"] == 0.0


@pytest.mark.slow
@pytest.mark.needs_jit
def test_saturation_fault_zero_is_never(monkeypatch):
    trace, sat, faults = _saturate(monkeypatch, {"saturation_fault_s": 0}, 14.0)
    assert sat and sat[-1] - sat[0] > 12.0
    assert faults == []
    assert trace[-1][1]["axes"]["1x"]["state"] == "saturated"
    # still correcting, at the clamp (a 1x sinusoid of 0.1 V amplitude, sampled by the polls)
    late = [abs(st["axes"]["1x"]["correction_v"]) for t, st, _ in trace if t > sat[0] + 2.0]
    assert max(late) <= 0.1 + 1e-9 and max(late) > 0.09


def test_ambctl_status_shows_the_automatic_resets():
    from daemon.ambctl_format import render_status
    ar = {"faults": ["displacement_limit", "error_growth"], "after_s": 1.0, "max_resets": 3,
          "window_s": 600.0,
          "axes": {"1x": {"auto_resets": 3, "in_window": 3, "exhausted": True, "pending": None,
                          "last": None},
                   "1y": {"auto_resets": 1, "in_window": 1, "exhausted": False,
                          "pending": "error_growth", "last": None},
                   "2x": {"auto_resets": 0, "in_window": 0, "exhausted": False, "pending": None,
                          "last": None},
                   "2y": {"auto_resets": 0, "in_window": 0, "exhausted": False, "pending": None,
                          "last": None}}}
    out = render_status({"state": "running", "axes": {}, "safety": {"auto_reset": ar}})
    line = out.splitlines()[-1]
    assert line.startswith("auto reset of displacement_limit, error_growth after 1 s, at most 3 "
                           "per 600 s:")
    assert "1x 3 EXHAUSTED" in line and "1y 1 pending error_growth" in line and "2y 0" in line
    # an older daemon without the block: no line, no error
    assert "auto reset" not in render_status({"state": "running", "axes": {}, "safety": {}})


def test_auto_reset_keys_are_validated_naming_key_value_and_expectation():
    cases = [({"faults": ["tach_lost"]}, "safety.auto_reset.faults[0]: got 'tach_lost'; "
                                        "expected one of 'nonfinite_input'"),
             ({"faults": "displacement_limit"}, "safety.auto_reset.faults: got "
                                                "'displacement_limit'; expected a list"),
             ({"after_s": 0.01}, "safety.auto_reset.after_s: got 0.01; expected >= the longest "
                                 "axes.*.fade_s (0.05 s)"),
             ({"max_resets": 2.5}, "safety.auto_reset.max_resets: got 2.5; expected an integer"),
             ({"max_resets": -1}, "safety.auto_reset.max_resets: got -1; expected an integer in "
                                  "[0, 1000]"),
             ({"window_s": 0}, "safety.auto_reset.window_s: got 0; expected a number in (0, "),
             ({"tries": 3}, "safety.auto_reset.tries: unknown key (value 3); expected one of the "
                            "keys allowed here: faults, after_s, max_resets, window_s")]
    for raw, msg in cases:
        with pytest.raises(ConfigError) as ei:
            build_config({"safety": {"auto_reset": raw}})
        assert msg in str(ei.value), (raw, str(ei.value))
    d = build_config({}).safety.auto_reset
    assert (d.faults, d.after_s, d.max_resets, d.window_s) == (
        ("displacement_limit", "error_growth"), 1.0, 3, 600.0)
    off = build_config({"safety": {"auto_reset": {"faults": []}}}).safety.auto_reset
    assert off.faults == ()
    # a longer fade needs a longer wait
    with pytest.raises(ConfigError, match=r"after_s: got 1.0; expected >= the longest axes\.\*\."
                                          r"fade_s \(2 s\)"):
        build_config({"axes": {"2y": {"fade_s": 2.0}}})


def test_default_state_dir_and_the_identified_table():
    assert default_state_dir({"STATE_DIRECTORY": "/var/lib/ambd"}) == "/var/lib/ambd"
    assert default_state_dir({"STATE_DIRECTORY": "/var/lib/ambd:/var/lib/x"}) == "/var/lib/ambd"
    assert default_state_dir({"XDG_STATE_HOME": "/home/u/.st"}) == "/home/u/.st/ambd"
    assert default_state_dir({"HOME": "/home/u"}) == "/home/u/.local/state/ambd"
    cfg = build_config({})
    assert cfg.telemetry.record_dir == "/tmp"
    p = cfg.secondary_path_file({"STATE_DIRECTORY": "/var/lib/ambd"})
    assert p == "/var/lib/ambd/secondary_path.json"
    assert not cfg.secondary_path_file({"HOME": "/home/u"}).startswith("/tmp")
    explicit = build_config({"lms": {"secondary_path_file": "/srv/sp.json"}})
    assert explicit.secondary_path_file({"STATE_DIRECTORY": "/var/lib/ambd"}) == "/srv/sp.json"
