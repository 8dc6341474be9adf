"""The control API (``docs/architecture.md``, "The control API"): what ``ambctl`` can ask.

:class:`ControlAPI` implements the interface ``daemon/control.py`` serves on the socket:
``status``, ``get``, ``set``, ``enable``, ``disable``, ``reset``, ``identify``, ``subscribe``,
``record``, ``version``; and the ``--summary-json`` summary.  It owns no state of its own: it
validates a request (type, finite, configured range; errors are ``ControlError`` naming the
key, the value and what is allowed), hands it to the part that owns what it changes, and
assembles the replies from those parts:

* parameters (set/enable/disable/reset) → ``Settings`` (``daemon/params.py``);
* records, faults, health, subscriptions → ``Monitor``, auto-reset → ``AutoReset``
  (``daemon/monitor.py``);
* attenuation references → ``Baseline`` (``daemon/baseline.py``);
* recording → ``Recording`` (``daemon/recorder.py``);
* identification → ``Identification`` (``daemon/identify.py``);
* the loop's counters and the process → ``Lifecycle`` (``daemon/lifecycle.py``).

May import: the modules above, daemon.shm, daemon.config, daemon.errors, lms_core (bank and
tach names; ``cli_args.package_version`` for ``version``), numpy/numba (versions).  Nothing
imports it but the supervisor.
"""

from __future__ import annotations

import dataclasses
import platform

import numba
import numpy as np
import structlog

from cliutil.args import package_version
from daemon import shm
from daemon.baseline import RUNOUT_WINDOW_S, runout_um
from daemon.config import AXES, AxisConfig
from daemon.config_values import check_field
from daemon.errors import ControlError
from daemon.lifecycle import restart_only_key
from daemon.monitor import Subscription, code_name, finite_round, volts_to_um
from daemon.params import peer_fields
from lms_core import bank as B
from lms_core.tach import TACH_IMPLAUSIBLE, TACH_LOST, TACH_NONE, TACH_STATE_NAMES

log = structlog.get_logger("ambd")

VERSION = package_version()     # pyproject.toml, through the installed package metadata

#: settable key -> AxisConfig field (aliases as the control protocol names them)
SETTABLE = {
    "mu": "mu", "leakage": "leakage", "leak": "leakage", "clamp": "clamp_v", "clamp_v": "clamp_v",
    "slew": "slew_v_per_s", "slew_v_per_s": "slew_v_per_s", "fade_s": "fade_s", "fade": "fade_s",
    "reference": "reference", "harmonics": "harmonics", "error": "error",
    "algorithm": "algorithm", "normalized": "normalized", "normalised": "normalized",
    "converge_s": "converge_s",
}

#: the loop figures the summary keeps (a subset of ``status.loop``)
SUMMARY_LOOP = ("rate_hz", "ticks", "deadline_misses", "deadlines", "samples_sent",
                "samples_processed", "samples_lost", "commands_late", "periods_unbridged",
                "backlogs", "backlog_max", "board_rearms", "host_latency_us", "commands_skipped",
                "horizon_periods", "horizon_ms", "wake_latency_us", "compute_us", "overruns",
                "io_latency_us")


def _why_not_settable(key) -> str:
    """What to do instead for a key ``set`` does not take live ('' for an unknown key)."""
    if not isinstance(key, str):
        return ""
    k = key.removeprefix("axes.").split(".")[-1] if key.startswith("axes.") else key
    if k == "taps" or restart_only_key(key):
        where = f"axes.<axis>.{k}" if k == "taps" else key
        return (f": it is fixed while ambd runs (it sizes the loop's memory or picks its "
                f"hardware); change {where} in the config file and restart ambd "
                "(systemctl restart ambd)")
    if k in ("mu_min", "mu_max"):
        return (f": the range a live set may choose comes from the config; change "
                f"axes.<axis>.{k} in the file and reload (systemctl reload ambd, or SIGHUP)")
    if k == "enabled":
        return ": use enable / disable"
    return ""


def _axes_arg(axes) -> list[str]:
    if axes is None or axes == "all":
        return list(AXES)
    if isinstance(axes, str):
        axes = [axes]
    out = []
    for a in axes:
        if a == "all":
            return list(AXES)
        if a not in AXES:
            raise ControlError(f"unknown axis {a!r}; expected one of 1x, 1y, 2x, 2y or all")
        if a not in out:
            out.append(a)
    if not out:
        raise ControlError("no axes given; expected one or more of 1x, 1y, 2x, 2y or all")
    return out


def _convert_field(key: str, field: str, value):
    """``value`` converted and checked as the config checks ``AxisConfig.field``; ControlError
    named by ``key`` (the protocol's name) otherwise."""
    try:
        return check_field(AxisConfig, field, value, key)
    except ValueError as exc:
        raise ControlError(str(exc)) from None


def check_set(key, value, axes, axes_cfg: dict, fs: float, rpm: float):
    """The checks of ``set`` that need only the request and the axes' settings: returns the
    ``AxisConfig`` field, the converted value and the axes (``_axes_arg``), or raises
    ControlError.  ``rpm``: the running speed (0 when unknown)."""
    if not isinstance(key, str) or key not in SETTABLE:
        raise ControlError(f"cannot set {key!r}{_why_not_settable(key)}; settable keys: "
                           + ", ".join(sorted(set(SETTABLE))))
    field = SETTABLE[key]
    axes = _axes_arg(axes)
    try:
        v = _convert_field(key, field, value)
    except ControlError as exc:
        if field != "mu":
            raise
        # name the range the operator may use, not only the type rule
        rng = "; ".join(f"{a} [{axes_cfg[a].mu_min:g}, {axes_cfg[a].mu_max:g}]" for a in axes)
        raise ControlError(f"{exc}; allowed range: {rng}") from None
    if field == "harmonics":
        nyq = fs / 2
        top = max(v)
        if top > 8:
            raise ControlError(f"harmonics {list(v)}: at most 8× is supported")
        if rpm > 0 and top * rpm / 60 >= nyq:
            raise ControlError(f"harmonics {list(v)}: {top}× at {rpm:.0f} rpm is "
                               f"{top * rpm / 60:.0f} Hz, not below fs/2 = {nyq:g} Hz")
    for a in axes:           # error auto needs the sync canceller (its weight is the 1× correction)
        ax = axes_cfg[a]
        if field == "error" and v == "auto" and ax.algorithm != "sync":
            raise ControlError(f"error 'auto' for {a}: needs algorithm sync (it has "
                               f"{ax.algorithm!r}); expected displacement or force, or set "
                               "algorithm sync first")
        if field == "algorithm" and v != "sync" and ax.error == "auto":
            raise ControlError(f"algorithm {v!r} for {a}: its error is 'auto', which needs "
                               "algorithm sync; set error displacement or force first")
    return field, v, axes


def _listed(x):
    return list(x) if isinstance(x, tuple) else x


class ControlAPI:
    """The control API over the supervisor's parts (see the module)."""

    def __init__(self, settings, life, monitor, autoreset, baseline, recording, ident):
        self._settings = settings
        self._life = life
        self._monitor = monitor
        self._autoreset = autoreset
        self._baseline = baseline
        self._recording = recording
        self._ident = ident

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        """The documented status object (issue 5 / docs/operating.md)."""
        rec = self._monitor.record()
        axes = {a: self._axis_status(a, i, rec) for i, a in enumerate(AXES)}
        tcode = int(rec[shm.R_TACH_STATE]) if rec is not None else 0
        safety = self._safety_status()
        if safety["reason"] == "samples_lost":
            # the loop writes a zero command while it has no samples (and logs no record):
            # report what is on the wire, not the last record's correction
            for a in AXES:
                axes[a]["correction_v"] = 0.0
        return {
            "state": self._monitor.daemon_state(),
            "safety": safety,
            "t": round(float(rec[shm.R_T]), 6) if rec is not None else None,
            "seq": int(rec[shm.R_BSEQ]) if rec is not None else None,
            "driver": self.driver_status(),
            "rpm": round(float(rec[shm.R_RPM]), 2) if rec is not None else None,
            "tach": TACH_STATE_NAMES[tcode] if 0 <= tcode < len(TACH_STATE_NAMES) else str(tcode),
            "axes": axes,
            "loop": self.loop_stats(),
            "identify": self._ident.status(),
        }

    def _axis_status(self, a: str, i: int, rec) -> dict:
        ax = self._settings.axes[a]
        enabled = self._settings.enabled[a]
        if rec is not None:
            code = int(rec[shm.R_STATE + i])
            fcode = int(rec[shm.R_FAULT + i])
            runout = round(volts_to_um(self._settings.cfg.sensor, rec[shm.R_RUNOUT + i]), 3)
            corr = float(rec[shm.R_CORR + i])
            wn = float(rec[shm.R_WNORM + i])
            mcode = int(rec[shm.R_MODE + i])
            head = finite_round(rec[shm.R_HEADROOM + i])
            omarg = finite_round(rec[shm.R_ORBIT_MARGIN + i])
        else:
            code, fcode, runout, corr, wn = 0, 0, None, 0.0, 0.0
            mcode, head, omarg = 0, None, None
        att, ref = self._baseline.attenuation(a, rec, i)
        return {
            "enabled": bool(enabled),
            "algorithm": ax.algorithm,
            "mu": ax.mu,
            "state": B.STATE_NAMES[code] if 0 <= code < len(B.STATE_NAMES) else str(code),
            "fault": code_name(B.FAULT_NAMES, fcode),
            "runout_um": runout,
            "attenuation_db": att,
            "attenuation_ref": ref,
            "correction_v": round(corr, 5),
            "weight_norm": round(wn, 5),
            "error": ax.error,
            "mode": B.MODE_NAMES[mcode] if 0 <= mcode < len(B.MODE_NAMES) else str(mcode),
            "headroom": head,
            "orbit_margin": omarg,
            "reconverge_events": self._monitor.reconverge_events[a],
            "touchdown_events": self._monitor.touchdown_events[a],
        }

    def _safety_status(self) -> dict:
        """The daemon-level safe state and why (docs/safety.md): ``samples_lost`` (reads time
        out: zero written, weights frozen) or ``link_degraded`` (sequence gaps or bad frames
        over their one-second thresholds: the same, held for a second); None when not safe."""
        st = self._life.status_blk
        m = self._monitor
        reason = None
        if st.get(shm.S_SAFE):
            reason = "samples_lost" if st.get(shm.S_STATE) == shm.LS_SAFE else "link_degraded"
        return {"reason": reason, "sample_loss_events": st.get(shm.S_SAMPLE_LOSS),
                "read_timeouts": st.get(shm.S_TIMEOUT_TICKS), "link_holds": st.get(shm.S_LINK_HOLDS),
                "seq_gaps": st.get(shm.S_SEQ_GAPS), "frames_bad": st.get(shm.S_FRAMES_BAD),
                "faults_raised": dict(m.faults_raised), "faults_cleared": dict(m.faults_cleared),
                "auto_reset": self._autoreset.status()}

    def driver_status(self) -> dict:
        st = self._life.status_blk
        return {"kind": self._settings.cfg.driver.kind, "frames_in": st.get(shm.S_FRAMES_IN),
                "frames_bad": st.get(shm.S_FRAMES_BAD), "seq_gaps": st.get(shm.S_SEQ_GAPS)}

    def loop_stats(self) -> dict:
        st = self._life.status_blk
        ring = self._life.ring
        ticks = st.get(shm.S_TICKS)
        start = st.get(shm.S_START_NS)
        last = st.get(shm.S_HEARTBEAT_NS)
        rate = None
        if ticks > 1 and last > start:
            rate = round((ticks - 1) / ((last - start) * 1e-9), 2)
        deadlines = bool(st.get(shm.S_DEADLINES_ON)) if ticks else True
        processed = st.get(shm.S_SAMPLES)
        lost = st.get(shm.S_SEQ_GAPS)
        horizon = st.get(shm.S_HORIZON)
        return {"rate_hz": rate, "ticks": ticks,
                "deadline_misses": st.get(shm.S_DEADLINE_MISSES) if deadlines else None,
                "deadlines": deadlines,
                "samples_sent": processed + lost, "samples_processed": processed,
                "samples_lost": lost, "commands_late": st.get(shm.S_CMDS_LATE),
                "periods_unbridged": st.get(shm.S_UNBRIDGED),
                "backlogs": st.get(shm.S_BACKLOGS), "backlog_max": st.get(shm.S_BACKLOG_MAX),
                "board_rearms": st.get(shm.S_REARMS),
                "commands_skipped": st.get(shm.S_CMDS_SKIPPED),
                "horizon_periods": horizon,
                "host_latency_us": (self._life.host_probe or {}).get("latency_us"),
                "horizon_ms": (round(horizon * 1e3 / self._settings.cfg.fs, 3) if horizon
                               else None),
                "overruns": st.get(shm.S_OVERRUNS), "sample_loss_events": st.get(shm.S_SAMPLE_LOSS),
                "telemetry_lost": int(ring.hdr[shm.T_OVERRUN]) if ring else 0,
                "wake_latency_us": st.histogram(shm.H_WAKE).summary_us(),
                "compute_us": st.histogram(shm.H_COMPUTE).summary_us(),
                "io_latency_us": st.histogram(shm.H_IO).summary_us()}

    def summary(self) -> dict:
        """The ``--summary-json`` object: per-axis runout over the last 0.2 s, against the
        0.2 s before each axis was enabled (``daemon/baseline.py``)."""
        m, sensor = self._monitor, self._settings.cfg.sensor
        n = int(RUNOUT_WINDOW_S * self._settings.cfg.fs)
        after = runout_um(sensor, m.hist.last(n))
        axes = {}
        for i, a in enumerate(AXES):
            w = self._baseline.before(a)
            before = runout_um(sensor, w)[i] if w is not None else None
            now = after[i]
            code = int(m.last[shm.R_STATE + i]) if m.have_last else 0
            fcode = int(m.last[shm.R_FAULT + i]) if m.have_last else 0
            att = (before / now) if (before is not None and now) else None
            axes[a] = {"runout_um_before": None if before is None else round(before, 6),
                       "runout_um": None if now is None else round(now, 6),
                       "attenuation": None if att is None else round(att, 3),
                       "state": B.STATE_NAMES[code],
                       "fault": code_name(B.FAULT_NAMES, fcode)}
        loop = self.loop_stats()
        return {"axes": axes, "loop": {k: loop[k] for k in SUMMARY_LOOP},
                "driver": self.driver_status()}

    # ------------------------------------------------------------------ parameters
    def get(self, key: str | None = None, axis: str | None = None) -> dict:
        axes = _axes_arg(axis)
        names = [f.name for f in dataclasses.fields(AxisConfig)]
        if key is None:
            keys = names
        else:
            k = SETTABLE.get(key, key)
            if k not in names:
                raise ControlError(f"unknown key {key!r}; expected one of {', '.join(names)}")
            keys = [k]
        s = self._settings
        return {k: {a: _listed(s.enabled[a] if k == "enabled" else getattr(s.axes[a], k))
                    for a in axes} for k in keys}

    def set(self, key: str, value, axes=None, peer: dict | None = None) -> dict:
        s, m = self._settings, self._monitor
        rpm = float(m.last[shm.R_RPM]) if m.have_last else 0.0
        field, v, axes = check_set(key, value, axes, s.axes, s.cfg.fs, rpm)
        with s.lock:
            if field == "error":        # the attenuation reference was in the other signal
                self._baseline.forget([a for a in axes if s.axes[a].error != v])
            new_axes = dict(s.axes)
            also = {}
            for a in axes:
                ax = new_axes[a]
                if field == "mu" and not (ax.mu_min <= v <= ax.mu_max):
                    raise ControlError(f"mu {v!r} for {a} is outside the allowed range "
                                       f"[{ax.mu_min:g}, {ax.mu_max:g}]")
                ch = {field: v}
                if field == "mu" and ax.converge_s > 0.0:
                    # the schedule does not use mu: a μ set live is meant to be used, so the
                    # axis goes to raw μ (set converge_s again to schedule)
                    ch["converge_s"] = 0.0
                    also[a] = {"old": ax.converge_s, "new": 0.0}
                new_axes[a] = dataclasses.replace(ax, **ch)
            old = {a: getattr(s.axes[a], field) for a in axes}
            s.apply(axes=new_axes)
        for a in axes:
            log.info("set", key=field, axis=a, old=_listed(old[a]), new=_listed(v),
                     **({"converge_s_old": also[a]["old"], "converge_s_new": 0.0} if a in also else {}),
                     **peer_fields(peer))
        res = {"key": field, "axes": {a: {"old": _listed(old[a]), "new": _listed(v)}
                                      for a in axes}}
        if also:
            res["also"] = {"converge_s": also}
        return res

    def enable(self, axes=None, peer: dict | None = None) -> dict:
        axes = _axes_arg(axes)
        self._check_tach_for_enable(axes)
        return self._set_enabled(axes, True, peer)

    def disable(self, axes=None, peer: dict | None = None) -> dict:
        return self._set_enabled(_axes_arg(axes), False, peer)

    def _check_tach_for_enable(self, axes) -> None:
        """Refuse ``enable`` at once while the tach has no speed (none, lost, implausible): the
        balancer cancels the running speed's harmonics, and an axis switched on then would only
        fault ``tach_lost``.  ``acquiring`` (edges seen, not locked yet) is let through."""
        m = self._monitor
        if not m.have_last or all(self._settings.enabled[a] for a in axes):
            return          # no record yet to judge by, or nothing would change
        tcode = int(m.last[shm.R_TACH_STATE])
        if tcode in (TACH_NONE, TACH_LOST, TACH_IMPLAUSIBLE):
            rpm = float(m.last[shm.R_RPM])
            why = {TACH_NONE: "no edge seen", TACH_LOST: "edges stopped",
                   TACH_IMPLAUSIBLE: "speed out of range"}[tcode]
            raise ControlError(f"enable: no locked tach (state {TACH_STATE_NAMES[tcode]}: {why}; "
                               f"{rpm:.0f} rpm): the balancer cancels the rotor speed's harmonics "
                               "and needs a locked tach at a running speed, an axis switched on "
                               "now would only fault tach_lost; spin the rotor up first (nothing "
                               "was enabled)")

    def _set_enabled(self, axes, on: bool, peer) -> dict:
        s = self._settings
        with s.lock:
            if self._ident.running:
                raise ControlError(f"{'enable' if on else 'disable'}: a secondary-path "
                                   "identification is running (the balancer is faded out until "
                                   "it is done); try again after its reply")
            if on and self._ident.path_mismatch:
                raise ControlError(f"enable: {self._ident.path_mismatch}")
            if on:
                # the runout the summary's attenuation is measured against: the records just
                # before the loop's present tick (attenuation_db's reference is not taken here:
                # the record's 1× runout is only meaningful once its demodulator settled)
                self._baseline.enabling([a for a in axes if not s.enabled[a]],
                                        int(self._life.status_blk.get(shm.S_TICKS)))
            changed = [a for a in axes if s.enabled[a] != on]
            s.apply(enabled={**s.enabled, **{a: on for a in axes}})
        for a in changed:
            log.info("enable" if on else "disable", axis=a, **peer_fields(peer))
        return {"axes": {a: {"enabled": on, "changed": a in changed} for a in axes}}

    def reset(self, axes=None, peer: dict | None = None) -> dict:
        axes = _axes_arg(axes)
        self._settings.reset(axes, peer)
        return {"axes": {a: {"reset": True} for a in axes}}

    # ------------------------------------------------------------------ the other parts
    def identify(self, peer: dict | None = None) -> dict:
        """Run the secondary-path identification (``daemon/identify.py``; blocks until done)."""
        return self._ident.identify(peer_fields(peer))

    def subscribe(self, rate_hz: float = 10.0) -> Subscription:
        return self._monitor.subscribe(rate_hz)

    def record(self, action: str, path: str | None = None, seconds: float | None = None,
               peer: dict | None = None, mkdir: bool = False, overwrite: bool = False) -> dict:
        """``start``, ``stop``, ``status`` (``daemon/recorder.py``, :class:`Recording`)."""
        return self._recording.command(action, path, seconds, peer_fields(peer), mkdir=mkdir,
                                       overwrite=overwrite)

    def version(self) -> dict:
        return {"ambd": VERSION, "python": platform.python_version(), "numpy": np.__version__,
                "numba": numba.__version__, "protocol": 1}
