"""The balance figures of a real-time run and issue 10's targets for them.

Shared by ``bench/bench_torture.py`` and the end-to-end tests (``from bench._figures import
...``; here because a bench must not import ``tests``), so that the bench reports exactly what
the tests assert.
Pure Python on the daemon's ``--summary-json`` object, the ``status`` observations of a
``_procs.Poller`` and (optionally) ``amb-hil serve``'s summary; nothing here imports pytest or
our packages.  Not real-time code.

The targets (issue 10), on any machine of the 2-core class, noisy or not:

* at the end of the run (the summary: runout over the last 0.2 s against the 0.2 s before the
  enable, from the recorded volts) every axis attenuated at least ``TARGET_ATTENUATION`` (500×);
* the loop processed at least ``PROCESSED_MIN`` (99.99 %) of the samples the board sent;
* from ``SETTLE_S`` (2 s) after the enable to the stop, the runout (the loop's own 1×
  demodulator in ``status``, polled) never above ``RISE_MAX`` (2) times its settled value.  The
  settled value is the median of that runout over the first ``SETTLED_WINDOW_S`` (0.5 s) from
  there, but never taken below what ``TARGET_ATTENUATION`` allows (``runout_um_before / 500``):
  once converged this plant sits at the sensor-noise floor, where a 0.2 s runout figure
  scatters by 10× from window to window (measured: 0.002 .. 0.04 µm on 1x at 75 µm
  uncontrolled), so a ratio to the floor itself would test the noise, not the balance.  A late
  command that the board cannot bridge kicks the rotor by tens of µm: far above either.
"""

from __future__ import annotations

AXES = ("1x", "1y", "2x", "2y")
TARGET_ATTENUATION = 500.0
PROCESSED_MIN = 0.9999
SETTLE_S = 2.0
SETTLED_WINDOW_S = 0.5
RISE_MAX = 2.0


def attenuation_min(summary: dict, axes=AXES) -> tuple[float, str]:
    """(smallest end-of-run attenuation over ``axes``, that axis); 0.0 for an axis without one
    (never enabled, or no runout figure)."""
    worst = None
    for a in axes:
        att = summary["axes"][a].get("attenuation") or 0.0
        if worst is None or att < worst[0]:
            worst = (float(att), a)
    return worst


def enabled_at(obs, axes=AXES) -> float | None:
    """Monotonic time of the first observation with every axis in ``axes`` enabled."""
    for t, st in obs:
        if all(st["axes"][a]["enabled"] for a in axes):
            return t
    return None


def runout_after_settling(obs, summary: dict, axes=AXES, settle_s: float = SETTLE_S) -> dict:
    """Per axis, from ``settle_s`` after the enable until the daemon began to stop:
    ``{"settled_um", "worst_um", "rise", "polls"}`` (``rise`` = worst / settled; see the module
    docstring for the settled value).  Empty when the axes were never all enabled."""
    t_on = enabled_at(obs, axes)
    if t_on is None:
        return {}
    t_set = t_on + settle_s
    after = [(t, st) for t, st in obs if t >= t_set
             and st.get("state") not in ("stopping", "stopped")]
    out = {}
    for a in axes:
        before = summary["axes"][a].get("runout_um_before") or 0.0
        vals = [(t, st["axes"][a]["runout_um"]) for t, st in after
                if st["axes"][a]["runout_um"] is not None]
        first = sorted(v for t, v in vals if t < t_set + SETTLED_WINDOW_S)
        level = first[len(first) // 2] if first else None
        settled = max(level or 0.0, before / TARGET_ATTENUATION)
        worst = max(v for _, v in vals) if vals else None
        out[a] = {"settled_um": settled, "worst_um": worst, "polls": len(vals),
                  "rise": (worst / settled) if (worst is not None and settled > 0) else None}
    return out


def sample_counts(summary: dict, bench: dict | None = None) -> dict:
    """``{"sent", "processed", "lost", "commands_late", "periods_unbridged"}`` of the run, as
    the loop counted them (``--summary-json`` ``loop``: ``samples_sent`` = processed + lost, a
    sample lost being one the board sent that no tick processed; ``commands_late``: answers
    that came after the board's next period began, bridged by its predictions;
    ``periods_unbridged``: periods the board had no prediction for).  ``bench``: ``amb-hil
    serve``'s summary, kept for the caller's report; the figures are the daemon's."""
    loop = summary["loop"]
    return {"sent": int(loop["samples_sent"]), "processed": int(loop["samples_processed"]),
            "lost": int(loop["samples_lost"]), "commands_late": loop.get("commands_late"),
            "periods_unbridged": loop.get("periods_unbridged")}


def status_counts(st: dict) -> dict:
    """``{"processed", "lost", "periods_unbridged"}`` so far, from one ``status`` object
    (differences of two give a stretch of the run)."""
    loop = st["loop"]
    return {"processed": int(loop["samples_processed"]), "lost": int(loop["samples_lost"]),
            "periods_unbridged": loop.get("periods_unbridged")}


def figures(summary: dict, obs, bench: dict | None = None, axes=AXES,
            settle_s: float = SETTLE_S) -> dict:
    """Everything the targets are judged on, in one dict (printed by the tests, tabled by the
    torture bench)."""
    att, att_axis = attenuation_min(summary, axes)
    ro = runout_after_settling(obs, summary, axes, settle_s)
    rises = [v["rise"] for v in ro.values() if v["rise"] is not None]
    worst = [v["worst_um"] for v in ro.values() if v["worst_um"] is not None]
    return {"attenuation_min": att, "attenuation_min_axis": att_axis,
            "attenuation": {a: summary["axes"][a].get("attenuation") for a in axes},
            "runout": ro, "rise_max": max(rises) if rises else None,
            "worst_runout_um": max(worst) if worst else None,
            "samples": sample_counts(summary, bench)}


TARGETS = ("attenuation", "samples", "runout")


def failures(fig: dict, targets=TARGETS) -> list[str]:
    """The ``targets`` (some of ``TARGETS``) that ``fig`` misses, one line each naming the
    figure and the target; [] when it meets them all."""
    bad = sorted(set(targets) - set(TARGETS))
    if bad:
        raise ValueError(f"targets {bad}: expected some of {TARGETS}")
    out = []
    if "attenuation" in targets and not fig["attenuation_min"] >= TARGET_ATTENUATION:
        out.append(f"attenuation at the end {fig['attenuation']} (min {fig['attenuation_min']:.1f}× "
                   f"on {fig['attenuation_min_axis']}): expected >= {TARGET_ATTENUATION:g}× on "
                   "every axis")
    s = fig["samples"]
    if "samples" in targets and not (s["sent"] > 0 and s["processed"] >= PROCESSED_MIN * s["sent"]):
        out.append(f"samples processed {s['processed']} of {s['sent']} sent ({s['lost']} lost): "
                   f"expected >= {PROCESSED_MIN * 100:g} %")
    if "runout" not in targets:
        return out
    if not fig["runout"]:
        out.append("runout after settling: the axes were never all enabled in the polled status")
    for a, r in fig["runout"].items():
        if r["polls"] == 0:
            out.append(f"{a}: no status polls from {SETTLE_S:g} s after the enable to the stop")
        elif not r["rise"] <= RISE_MAX:
            out.append(f"{a}: runout after settling up to {r['worst_um']:.3f} µm, {r['rise']:.1f}× "
                       f"its settled {r['settled_um']:.3f} µm: expected <= {RISE_MAX:g}×")
    return out
