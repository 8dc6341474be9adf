"""How ``ambctl`` prints: the status table, settings trees, changes, JSON (no I/O but stdout).

Owns: :func:`render_status` (the terminal view of the status object, used by ``status`` and
``watch``), :func:`print_tree`, :func:`print_json`, :func:`describe_change` and the cell format
:func:`fmt_value` (``None`` -> ``-``, booleans yes/no).  Imports only the standard library and
``daemon.ambctl_client`` (the axis order).  Not real-time code.
"""

from __future__ import annotations

import json
from typing import Any

from daemon.ambctl_client import AXES


def print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


def mode_text(a: dict) -> str:
    """The error mode in use; with `error: auto` marked so (`auto:force`)."""
    mode = a.get("mode")
    if mode is None:
        return "-"
    return f"auto:{mode}" if a.get("error") == "auto" else str(mode)


def fmt_value(v: Any, spec: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float) and spec:
        return format(v, spec)
    if isinstance(v, (list, tuple)):
        return ",".join(fmt_value(x) for x in v)
    return str(v)


def print_tree(obj: Any, indent: int = 0) -> None:
    pad = "  " * indent
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict):
                print(f"{pad}{k}:")
                print_tree(v, indent + 1)
            else:
                print(f"{pad}{k}: {fmt_value(v)}")
    else:
        print(f"{pad}{fmt_value(obj)}")


def _pct(d: Any, key: str) -> str:
    if isinstance(d, dict):
        return fmt_value(d.get(key), ".0f")
    return "-"


def render_status(st: dict) -> str:
    """A terminal rendering of the status object (used by ``status`` and ``watch``)."""
    lines = []
    drv = st.get("driver") or {}
    lines.append(f"ambd {st.get('state', '?')}   driver {drv.get('kind', '?')} "
                 f"(frames {fmt_value(drv.get('frames_in'))}, bad {fmt_value(drv.get('frames_bad'))}, "
                 f"seq gaps {fmt_value(drv.get('seq_gaps'))})")
    lines.append(f"speed {fmt_value(st.get('rpm'), '.0f')} rpm   tach {fmt_value(st.get('tach'))}")
    lp = st.get("loop") or {}
    wl, cu = lp.get("wake_latency_us"), lp.get("compute_us")
    dl = (f"deadline misses {fmt_value(lp.get('deadline_misses'))}"
          if lp.get("deadlines", True) else "lockstep: no deadline")
    lines.append(f"loop {fmt_value(lp.get('rate_hz'), '.0f')} Hz   ticks {fmt_value(lp.get('ticks'))}   "
                 f"{dl}   wake p99 {_pct(wl, 'p99')} us "
                 f"max {_pct(wl, 'max')} us   compute p99 {_pct(cu, 'p99')} us max {_pct(cu, 'max')} us")
    lines.append(f"samples sent {fmt_value(lp.get('samples_sent'))}   processed "
                 f"{fmt_value(lp.get('samples_processed'))}   lost {fmt_value(lp.get('samples_lost'))}   "
                 f"commands late {fmt_value(lp.get('commands_late'))} (bridged)   unbridged "
                 f"{fmt_value(lp.get('periods_unbridged'))}   horizon {fmt_value(lp.get('horizon_ms'))} ms   "
                 f"host p99.9 {_pct(lp.get('host_latency_us'), 'p999')} us")
    lines.append("")
    lines.append(f"{'axis':<5}{'on':<4}{'algorithm':<11}{'mu':>10}  {'state':<11}{'fault':<15}"
                 f"{'runout um':>10}{'atten dB':>10}{'corr V':>9}{'|w|':>9}  {'mode':<13}"
                 f"{'headroom':>9}{'orbit mgn':>10}")
    axes = st.get("axes") or {}
    for name in AXES:
        a = axes.get(name)
        if not isinstance(a, dict):
            continue
        lines.append(f"{name:<5}{fmt_value(a.get('enabled')):<4}{fmt_value(a.get('algorithm')):<11}"
                     f"{fmt_value(a.get('mu'), '.4g'):>10}  {fmt_value(a.get('state')):<11}"
                     f"{fmt_value(a.get('fault')):<15}{fmt_value(a.get('runout_um'), '.2f'):>10}"
                     f"{fmt_value(a.get('attenuation_db'), '.1f'):>10}{fmt_value(a.get('correction_v'), '.3f'):>9}"
                     f"{fmt_value(a.get('weight_norm'), '.3g'):>9}  {mode_text(a):<13}"
                     f"{fmt_value(a.get('headroom'), '+.2f'):>9}{fmt_value(a.get('orbit_margin'), '+.2f'):>10}")
    ar = (st.get("safety") or {}).get("auto_reset")
    if isinstance(ar, dict) and isinstance(ar.get("axes"), dict):
        faults = ", ".join(ar.get("faults") or []) or "none"
        parts = []
        for name in AXES:
            x = ar["axes"].get(name)
            if not isinstance(x, dict):
                continue
            txt = f"{name} {fmt_value(x.get('auto_resets'))}"
            if x.get("exhausted"):
                txt += " EXHAUSTED (ambctl reset)"
            elif x.get("pending"):
                txt += f" pending {x['pending']}"
            parts.append(txt)
        lines.append("")
        lines.append(f"auto reset of {faults} after {fmt_value(ar.get('after_s'), 'g')} s, at most "
                     f"{fmt_value(ar.get('max_resets'))} per {fmt_value(ar.get('window_s'), 'g')} s: "
                     + ", ".join(parts))
    ident = st.get("identify")
    if isinstance(ident, dict) and ident.get("running"):
        lines.append("")
        lines.append(f"identify: {fmt_value(ident.get('phase'))}, {fmt_value(ident.get('ticks'))}/"
                     f"{fmt_value(ident.get('ticks_total'))} probe ticks")
    return "\n".join(lines)


def describe_change(key: str, res: dict) -> str:
    axes = res.get("axes")
    if isinstance(axes, dict) and axes:
        parts = []
        for name, ch in axes.items():
            if isinstance(ch, dict) and ("old" in ch or "new" in ch):
                parts.append(f"{name} {fmt_value(ch.get('old'))} -> {fmt_value(ch.get('new'))}")
            else:
                parts.append(f"{name} {fmt_value(ch)}")
        text = f"{res.get('key', key)}: " + ", ".join(parts)
        cs = (res.get("also") or {}).get("converge_s")
        if isinstance(cs, dict) and cs:
            text += ("\nconverge_s: " + ", ".join(f"{n} {fmt_value(c.get('old'))} -> "
                                                 f"{fmt_value(c.get('new'))}" for n, c in cs.items())
                     + " (raw mu now; `ambctl set converge_s 0.2` schedules mu again)")
        return text
    return f"{key}: " + json.dumps(res)
