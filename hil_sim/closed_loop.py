"""The LMS bank in the closed-loop HIL simulation (``amb-hil simulate --lms ...``).

``add_arguments(parser)`` adds the LMS options to ``amb-hil simulate``; ``configure(args)``
turns them into a :class:`~lms_core.bank.Bank` and the settings block to switch on;
``run(plant, seconds, cfg)`` simulates with the bank as the controller, switching it on at
``cfg.on_at``; ``summary_additions(res, cfg, bank)`` gives the ``--json`` additions.  The
benchmark's convergence times (``convergence_times``) use the same path.

Runout figures come from ``hil_sim.simulate.runout`` (sensor volts through the exact inverse
of eq. 7, projected on the rotor angle over 0.2 s), as in the rest of ``amb-hil simulate``.
Not real-time code.

The harness lives with the plant it drives: it imports ``hil_sim`` (simulate, plant),
``lms_core`` (the bank it tests), ``drivers.sample`` and ``cliutil``; ``lms_core`` never
imports it (docs/architecture.md, "Layering").
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field

import numpy as np

from drivers.sample import AXES
from lms_core import bank as B
from cliutil.args import nonneg, number
from lms_core.measure import sync_amplitude

LMS_CHOICES = ("off", "paper", "fxlms", "sync")
#: the reference each algorithm uses unless --reference says otherwise
DEFAULT_REFERENCE = {"paper": "sine", "fxlms": "sine", "sync": "sync"}
DEFAULT_MU = 0.01


@dataclass
class LmsConfig:
    algorithm: str = "sync"
    axes: tuple[int, ...] = (0, 1, 2, 3)
    mu: float = DEFAULT_MU
    converge_s: float = 0.0      # > 0 (sync): the convergence schedule, mu is then not used
    taps: int = 20
    reference: str = "sync"
    harmonics: tuple[int, ...] = (1,)
    error: str = "displacement"
    on_at: float = 0.5
    fs: float = 2000.0
    extra: dict = field(default_factory=dict)   # SET_* column -> value overrides

    def settings(self) -> np.ndarray:
        """The settings block with the chosen axes enabled."""
        s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
        algo = B.ALGORITHM_NAMES.index(self.algorithm)
        s[:, B.SET_ALGORITHM] = algo
        s[:, B.SET_MU] = self.mu
        s[:, B.SET_CONVERGE_S] = self.converge_s
        s[:, B.SET_REFERENCE] = B.REFERENCE_NAMES.index(self.reference)
        s[:, B.SET_HARMONICS] = float(sum(1 << (h - 1) for h in self.harmonics))
        s[:, B.SET_ERROR] = B.ERROR_NAMES.index(self.error)
        # the paper's eq. 12 has a plain step; the others use their normalised forms
        s[:, B.SET_NORMALISE] = 0.0 if self.algorithm == "paper" else 1.0
        # filtered-x: the complex gain is exact for a sine; broadband pulses need the FIR model
        if self.algorithm == "fxlms" and self.reference in ("pulse", "pulse-zero-mean"):
            s[:, B.SET_PATH_MODEL] = B.PATH_FIR
        for col, v in self.extra.items():
            s[:, col] = v
        for a in self.axes:
            s[a, B.SET_ENABLE] = 1.0
        return s

    def as_json(self) -> dict:
        s = self.settings()
        d = {"algorithm": self.algorithm, "axes": [AXES[a] for a in self.axes], "mu": self.mu,
             "converge_s": self.converge_s, "taps": self.taps, "reference": self.reference, "harmonics": list(self.harmonics),
             "error": self.error, "on_at_s": self.on_at}
        if self.error == "auto":
            lim_v = float(s[0, B.SET_ORBIT_LIMIT_V])
            from lms_core.measure import sensor_volts_to_metres
            d["orbit_limit_um"] = round(float(sensor_volts_to_metres(lim_v)) * 1e6, 3)
        if self.algorithm == "fxlms":
            d["path_model"] = "fir" if s[0, B.SET_PATH_MODEL] == B.PATH_FIR else "gain"
        return d


# --- command line -------------------------------------------------------------------------------

def _axes_arg(text: str) -> tuple[int, ...]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in AXES]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"got {text!r}; expected a comma list of {', '.join(AXES)}")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"got {text!r}; an axis is listed twice")
    return tuple(sorted(AXES.index(n) for n in names))


def _harmonics_arg(text: str) -> tuple[int, ...]:
    try:
        hs = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}; expected a comma list of integers 1..{B.MAX_HARMONICS}") from None
    if not hs or any(not 1 <= h <= B.MAX_HARMONICS for h in hs) or len(set(hs)) != len(hs):
        raise argparse.ArgumentTypeError(f"got {text!r}; expected distinct integers 1..{B.MAX_HARMONICS}")
    return tuple(sorted(hs))


_mu_arg = number(float, nonneg, "got {text!r}; expected a number >= 0",
                 "got {text!r}; expected a finite number >= 0", "_mu_arg")
_taps_arg = number(int, lambda v: 1 <= v <= 4096, "got {text!r}; expected an integer 1..4096",
                   "got {text!r}; expected an integer 1..4096", "_taps_arg")
_time_arg = number(float, nonneg, "got {text!r}; expected seconds >= 0",
                   "got {text!r}; expected seconds >= 0", "_time_arg")


#: --error auto's orbit limit, µm: 0.4 of the 200 µm touchdown clearance (daemon
#: ``safety.orbit_limit_m``; provenance in systemd/ambd-sim.yaml); bank.DEFAULT_SETTINGS holds it
#: in sensor volts (eq. 7)
DEFAULT_ORBIT_LIMIT_UM = 80.0
_orbit_arg = number(float, lambda v: 0 < v < 200, "got {text!r}; expected micrometres in (0, 200)",
                    "got {text!r}; expected micrometres in (0, 200) (the touchdown clearance is 200)",
                    "_orbit_arg")


def orbit_limit_v(um: float) -> float:
    """Eq. 7 with the plant's sensor defaults: the sensor volts of a ``um`` µm orbit."""
    x = um * 1e-6
    return 5000.0 * x + 24e9 * x ** 3


#: the converters, for other command lines with the same options (``amb-hil sweep``)
axes_arg = _axes_arg
harmonics_arg = _harmonics_arg
time_arg = _time_arg


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the LMS options to ``amb-hil simulate`` (``--fs``, ``--rpm-ramp``, ``--rpm-end`` are
    the plant's own options)."""
    g = p.add_argument_group("adaptive balancing (lms_core)")
    g.add_argument("--lms", choices=LMS_CHOICES, default="off",
                   help="algorithm: off (PIDs only, default), paper (eq. 11-12), fxlms, sync")
    g.add_argument("--axes", type=_axes_arg, default=(0, 1, 2, 3), metavar="1x[,1y,2x,2y]",
                   help="axes the LMS controls (default all four)")
    g.add_argument("--mu", type=_mu_arg, default=DEFAULT_MU, help=f"step size (default {DEFAULT_MU})")
    g.add_argument("--converge-s", type=_time_arg, default=0.0, metavar="SECONDS",
                   help="sync: the time to 20 dB to schedule mu for over speed (the path table "
                        "picks mu and the per-axis or plane form); 0 = raw --mu (default)")
    g.add_argument("--taps", type=_taps_arg, default=20, help="FIR taps for paper/fxlms (default 20)")
    g.add_argument("--reference", choices=B.REFERENCE_NAMES, default=None,
                   help="reference: pulse (paper Table 1), pulse-zero-mean, sine, sync "
                        "(default: sine for paper/fxlms, sync for sync)")
    g.add_argument("--harmonics", type=_harmonics_arg, default=(1,), metavar="1[,2,3]",
                   help="harmonics of the speed to cancel (default 1)")
    g.add_argument("--error", choices=B.ERROR_NAMES, default="displacement",
                   help="error signal: displacement (sensor), force (sync part of the control "
                        "voltage) or auto (sync: per bearing, displacement while the correction "
                        "fits the clamp, force above it, bounded by --orbit-limit-um)")
    g.add_argument("--orbit-limit-um", type=_orbit_arg, default=None, metavar="UM",
                   help=f"--error auto: the 1x orbit force mode may reach, um (default "
                        f"{DEFAULT_ORBIT_LIMIT_UM:g} = 0.4 of the 200 um touchdown clearance)")
    g.add_argument("--lms-on-at", type=_time_arg, default=0.5, metavar="SECONDS",
                   help="time the LMS is switched on (default 0.5 s)")


def configure(args) -> tuple[LmsConfig | None, str | None]:
    """``(config, None)`` or ``(None, one-line error naming the argument)``; config None for off."""
    if args.lms == "off":
        for name, default in (("reference", None), ("harmonics", (1,)), ("error", "displacement"),
                              ("orbit_limit_um", None)):
            if getattr(args, name) != default:
                return None, f"argument --{name.replace('_', '-')}: needs --lms paper|fxlms|sync"
        return None, None
    if args.lms_on_at >= args.seconds - 0.2:
        return None, (f"argument --lms-on-at: {args.lms_on_at:g} s leaves less than 0.2 s of a "
                      f"{args.seconds:g} s run to measure")
    if args.lms_on_at < 0.2:
        return None, f"argument --lms-on-at: {args.lms_on_at:g} s; expected >= 0.2 s (the runout before is measured over 0.2 s)"
    ref = args.reference or DEFAULT_REFERENCE[args.lms]
    if args.lms == "sync" and ref not in ("sync", "sine"):
        return None, f"argument --reference: {ref} is a FIR reference; --lms sync uses the rotor angle (sync)"
    if args.error == "auto" and args.lms != "sync":
        return None, f"argument --error: auto needs --lms sync (got --lms {args.lms})"
    if args.orbit_limit_um is not None and args.error != "auto":
        return None, f"argument --orbit-limit-um: {args.orbit_limit_um:g} needs --error auto (got --error {args.error})"
    if args.converge_s > 0 and args.lms != "sync":
        return None, f"argument --converge-s: {args.converge_s:g} s needs --lms sync (got --lms {args.lms})"
    cfg = LmsConfig(algorithm=args.lms, axes=tuple(args.axes), mu=args.mu, taps=args.taps,
                    converge_s=args.converge_s,
                    reference=ref, harmonics=tuple(args.harmonics), error=args.error,
                    on_at=args.lms_on_at, fs=args.fs)
    if args.orbit_limit_um is not None:
        cfg.extra[B.SET_ORBIT_LIMIT_V] = orbit_limit_v(args.orbit_limit_um)
    return cfg, None


def make_bank(cfg: LmsConfig, path=None) -> B.Bank:
    bank = B.Bank(fs=cfg.fs, taps=cfg.taps, path=path)
    s = cfg.settings()
    s[:, B.SET_ENABLE] = 0.0
    bank.apply(s)
    return bank


def run(plant, seconds: float, cfg: LmsConfig, bank: B.Bank | None = None, on_tick=None,
        record_status: bool = False, warmup: bool = True):
    """Closed loop with the bank switched on at ``cfg.on_at``; returns ``(res, bank, status)``
    (``status``: float64[n, 4, N_STATUS] per tick if ``record_status``, else None).
    ``warmup`` compiles the bank's and the plant's kernels first (``Bank.warmup``,
    ``Plant.warmup``); a caller that runs many cases in one process (``amb-hil sweep``) warms
    up once and passes False."""
    from hil_sim import simulate

    bank = make_bank(cfg) if bank is None else bank
    on = cfg.settings()
    k_on = int(round(cfg.on_at * plant.fs))
    n = int(round(seconds * plant.fs))
    status = np.zeros((n, 4, B.N_STATUS)) if record_status else None
    changes = []                    # (t_s, rpm, axis, from, to): error = auto's mode changes
    mode = bank.status[:, B.ST_MODE].copy()

    def hook(k, pl):
        if k > 0 and not np.array_equal(bank.status[:, B.ST_MODE], mode):
            for a in np.flatnonzero(bank.status[:, B.ST_MODE] != mode):
                changes.append(((k - 1) / plant.fs, float(bank.tach_status[0]), AXES[a],
                                B.MODE_NAMES[int(mode[a])], B.MODE_NAMES[int(bank.status[a, B.ST_MODE])]))
            mode[:] = bank.status[:, B.ST_MODE]
        if k == k_on:
            bank.apply(on)
        if status is not None and k > 0:
            status[k - 1] = bank.status
        if on_tick is not None:
            on_tick(k, pl)

    if warmup:
        bank.warmup()
    res = simulate.run(plant, seconds, bank, on_tick=hook, warmup=warmup)
    res.meta["mode_changes"] = changes
    if status is not None:
        status[-1] = bank.status
    return res, bank, status


def _sync_control(res, t0: float, t1: float) -> list[float]:
    i0, i1 = int(round(t0 * res.fs)), int(round(t1 * res.fs))
    return [sync_amplitude(res.control_v[i0:i1, a], res.angle[i0:i1], 1)[0] for a in range(4)]


def summary_additions(res, cfg: LmsConfig, bank: B.Bank, window_s: float = 0.2) -> dict:
    """``--json`` additions: per axis ``runout_um_before`` (last 0.2 s before the LMS is on),
    ``attenuation`` (that over the final ``runout_um``), the bank's ``lms_state``/``lms_fault``
    and ``lms_reconverge`` (re-convergence events: a sudden imbalance change detected) and,
    for ``--error force`` or ``auto``, ``sync_control_v_before``/``_after``."""
    from hil_sim import simulate

    before = simulate.runout(res, window_s, t_end=cfg.on_at)
    after = simulate.runout(res, window_s)
    axes = {}
    ctrl = cfg.error in ("force", "auto")
    if ctrl:
        cb = _sync_control(res, cfg.on_at - window_s, cfg.on_at)
        ca = _sync_control(res, res.sim_seconds - window_s, res.sim_seconds)
    for a, name in enumerate(AXES):
        rb = before[name]["runout_um"]
        ra = after[name]["runout_um"]
        d = {"runout_um_before": rb, "attenuation": rb / ra if ra > 0 else math.inf,
             "lms_enabled": a in cfg.axes, "lms_state": bank.state_name(a), "lms_fault": bank.fault_name(a),
             "lms_reconverge": bank.reconverge_count(a)}
        if cfg.error == "auto":
            st = bank.status[a]
            d["lms_mode"] = B.MODE_NAMES[int(st[B.ST_MODE])]
            d["headroom"] = _finite(st[B.ST_HEADROOM])
            d["orbit_margin"] = _finite(st[B.ST_ORBIT_MARGIN])
        if ctrl:
            d["sync_control_v_before"] = cb[a]
            d["sync_control_v_after"] = ca[a]
            d["control_attenuation"] = cb[a] / ca[a] if ca[a] > 0 else math.inf
        axes[name] = d
    out = {"lms": cfg.as_json(), "axes": axes,
           "tach": {"rpm": float(bank.tach_status[0]), "state": bank.tach_state_name()}}
    if cfg.error == "auto":
        out["mode_changes"] = [{"t_s": round(t, 4), "rpm": round(r, 1), "axis": ax, "from": f, "to": z}
                               for t, r, ax, f, z in res.meta.get("mode_changes", [])]
    return out


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


def merge_summary(out: dict, add: dict) -> dict:
    out["lms"] = add["lms"]
    out["tach"] = add["tach"]
    if "mode_changes" in add:
        out["mode_changes"] = add["mode_changes"]
    for name, d in add["axes"].items():
        out["axes"][name].update(d)
    return out


def text_lines(out: dict) -> list[str]:
    """Human-readable lines for ``amb-hil simulate --lms ...`` (after the plant's own table)."""
    lms = out["lms"]
    step = (f"converge_s {lms['converge_s']:g} s" if lms.get("converge_s") else f"mu {lms['mu']:g}")
    lines = [f"LMS {lms['algorithm']} on {','.join(lms['axes'])} at {lms['on_at_s']:g} s: {step}, "
             f"reference {lms['reference']}, harmonics {lms['harmonics']}, error {lms['error']}"
             + (f", {lms['taps']} taps" if lms["algorithm"] != "sync" else "")]
    hdr = f"{'axis':>6} {'before_um':>10} {'after_um':>9} {'attenuation':>12} {'state':>11} {'fault':>12}"
    auto = lms["error"] == "auto"
    if auto:
        hdr += f" {'mode':>12} {'headroom':>8} {'orbit_margin':>12}"
    if lms["error"] in ("force", "auto"):
        hdr += f" {'ctrl_V_before':>13} {'ctrl_V_after':>12}"
    lines.append(hdr)
    for name in AXES:
        a = out["axes"][name]
        row = (f"{name:>6} {a['runout_um_before']:10.3f} {a['runout_um']:9.3f} {a['attenuation']:11.1f}x "
               f"{a['lms_state']:>11} {str(a['lms_fault'] or '-'):>12}")
        if auto:
            fmt = (lambda v: "-" if v is None else f"{v:+.2f}")
            row += f" {a['lms_mode']:>12} {fmt(a['headroom']):>8} {fmt(a['orbit_margin']):>12}"
        if lms["error"] in ("force", "auto"):
            row += f" {a['sync_control_v_before']:13.4f} {a['sync_control_v_after']:12.5f}"
        lines.append(row)
    if auto:
        ch = out.get("mode_changes", [])
        lines.append(f"mode changes: {len(ch)}" + "".join(
            f"\n  {c['t_s']:.3f} s {c['rpm']:,.0f} rpm {c['axis']}: {c['from']} -> {c['to']}" for c in ch))
    return lines


# --- benchmark helper -------------------------------------------------------------------------------

def _runout_track(res, t_on: float, window_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """1× runout (µm, true displacement) on sliding windows after ``t_on``: (times, (m, 4))."""
    w = int(round(window_s * res.fs))
    i_on = int(round(t_on * res.fs))
    starts = np.arange(i_on, res.t.shape[0] - w, max(1, w // 5))
    vals = np.zeros((starts.size, 4))
    for j, i in enumerate(starts):
        for a in range(4):
            vals[j, a] = sync_amplitude(res.disp_m[i:i + w, a], res.angle[i:i + w], 1)[0] * 1e6
    return (starts + w) / res.fs - t_on, vals


def time_to(res, t_on: float, before: np.ndarray, db: float, axes) -> float:
    """Seconds after ``t_on`` from which the runout of every axis in ``axes`` stays below
    ``before·10^(−db/20)`` until the end (inf if never)."""
    return times_to(res, t_on, before, (db,), axes)[0]


def times_to(res, t_on: float, before: np.ndarray, dbs, axes) -> list[float]:
    """:func:`time_to` for each level in ``dbs`` from one runout track (true displacement,
    0.05 s windows every 10 ms after ``t_on``)."""
    t, v = _runout_track(res, t_on)
    out = []
    for db in dbs:
        lim = before * 10.0 ** (-db / 20.0)
        ok = np.all(v[:, list(axes)] <= lim[list(axes)], axis=1)
        if ok.size == 0 or not ok[-1]:
            out.append(math.inf)
            continue
        bad = np.flatnonzero(~ok)
        out.append(float(t[bad[-1] + 1]) if bad.size else float(t[0]))
    return out


def convergence_times(quick: bool = False) -> list[tuple[str, str, str, str, str]]:
    """Rows ``(configuration, axes, t20, t40, final attenuation)`` at 12,000 rpm, paper imbalance."""
    from hil_sim.plant import Plant

    seconds = 3.5
    rows = []
    cases = [
        ("paper LMS eq. 11-12, sine ref, μ 0.01", "paper", "sine", 0.01, (0,)),
        ("paper LMS eq. 11-12, mean-removed tach pulse, μ 0.01", "paper", "pulse-zero-mean", 0.01, (0,)),
        ("filtered-x, sine ref, μ 0.01", "fxlms", "sine", 0.01, (0,)),
        ("sync canceller 1×, μ 0.01", "sync", "sync", 0.01, (0,)),
        ("sync canceller 1×, μ 0.01", "sync", "sync", 0.01, (0, 1, 2, 3)),
    ]
    if quick:
        cases = cases[2:4]
    for label, algo, ref, mu, axes in cases:
        cfg = LmsConfig(algorithm=algo, axes=axes, mu=mu, reference=ref, on_at=0.5)
        plant = Plant(rpm=12000.0, imbalance="paper", seed=0)
        res, bank, _ = run(plant, seconds, cfg)
        i0, i1 = int(0.3 * res.fs), int(0.5 * res.fs)
        before = np.array([sync_amplitude(res.disp_m[i0:i1, a], res.angle[i0:i1], 1)[0] * 1e6 for a in range(4)])
        t20 = time_to(res, cfg.on_at, before, 20.0, axes)
        t40 = time_to(res, cfg.on_at, before, 40.0, axes)
        i0 = res.t.shape[0] - int(0.2 * res.fs)
        after = np.array([sync_amplitude(res.disp_m[i0:, a], res.angle[i0:], 1)[0] * 1e6 for a in range(4)])
        att = min(before[a] / after[a] for a in axes)
        fmt = (lambda t: "never" if not math.isfinite(t) else f"{t:.2f} s")
        rows.append((label, ",".join(AXES[a] for a in axes), fmt(t20), fmt(t40), f"{att:.0f}× (worst axis)"))
    return rows


def runup_attenuation(rpm0: float = 6000.0, rpm1: float = 30000.0, ramp: float = 1000.0,
                      settle_s: float = 1.0, window_s: float = 0.2) -> tuple[float, np.ndarray]:
    """Issue 3 item 5: natural imbalance, run-up ``rpm0``→``rpm1`` at ``ramp`` rpm/s with the
    default sync canceller on from 0.5 s; the same run without LMS as the reference.  Returns
    (worst attenuation over all axes and windows from ``settle_s`` after switching on to the
    end, per-window worst attenuation)."""
    from hil_sim import simulate
    from hil_sim.plant import Plant

    seconds = (rpm1 - rpm0) / ramp + 1.0
    cfg = LmsConfig(on_at=0.5)
    res, bank, _ = run(Plant(rpm=rpm0, rpm_ramp=ramp, rpm_end=rpm1, imbalance="natural", seed=0), seconds, cfg)
    ref = simulate.run(Plant(rpm=rpm0, rpm_ramp=ramp, rpm_end=rpm1, imbalance="natural", seed=0), seconds)
    w = int(round(window_s * res.fs))
    i0 = int(round((cfg.on_at + settle_s) * res.fs))
    worst = []
    for i in range(i0, res.t.shape[0] - w + 1, w):
        a = [sync_amplitude(res.disp_m[i:i + w, k], res.angle[i:i + w], 1)[0] for k in range(4)]
        b = [sync_amplitude(ref.disp_m[i:i + w, k], ref.angle[i:i + w], 1)[0] for k in range(4)]
        worst.append(min(b[k] / a[k] for k in range(4)))
    worst = np.array(worst)
    return float(worst.min()), worst


def speed_sweep(speeds=(1000.0, 2700.0, 4200.0, 6000.0, 12000.0, 24000.0, 40000.0),
                imbalance: str = "natural", seconds: float = 3.0) -> list[tuple[float, dict, list[str]]]:
    """Issue 3 item 4: the default configuration (sync, all four axes, on at 0.5 s) at each
    constant speed; returns ``(rpm, {axis: attenuation}, [state/fault per axis])``."""
    from hil_sim.plant import Plant

    rows = []
    for rpm in speeds:
        cfg = LmsConfig(on_at=0.5)
        res, bank, _ = run(Plant(rpm=float(rpm), imbalance=imbalance, seed=0), seconds, cfg)
        add = summary_additions(res, cfg, bank)
        att = {n: add["axes"][n]["attenuation"] for n in AXES}
        st = [f"{add['axes'][n]['lms_state']}" + (f"/{add['axes'][n]['lms_fault']}" if add["axes"][n]["lms_fault"] else "")
              for n in AXES]
        rows.append((float(rpm), att, st))
    return rows
