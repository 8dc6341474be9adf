"""Stability maps and the text summary of an ``amb-hil sweep`` table.

:func:`plot` writes one PNG: a row of four heat maps per algorithm × imbalance —

1. attenuation (dB, worst LMS axis) over μ × rpm at the path-phase error nearest 0,
2. time to 20 dB over μ × rpm, same slice,
3. attenuation over μ × path-phase error, worst over every rpm of the grid,
4. time to 20 dB over μ × path-phase error, worst over every rpm.

Over seeds a cell shows the worst case (lowest dB, longest time); it is *stable* when every
case in it is (no LMS axis faulted and the attenuation > 0 dB, ``sweep_case``).  The black line
is the stable/unstable boundary, × marks an unstable cell, grey "never" a time to 20 dB that was
not reached in the run.  The dashed line is the default μ (``amb-hil simulate --mu``,
``hil_sim.closed_loop.DEFAULT_MU``); the star is the shipped configuration
(:data:`SHIPPED`: the daemon's default axis, ``sync`` at that μ, with the identified path at the
shipped sim config's 12,000 rpm), on the rows of its algorithm.

:func:`summary_lines`: per algorithm and imbalance, the μ values of the grid that reach 20 dB
(worst axis, worst seed) and are stable at every rpm of the grid with the path as identified,
and, at the default μ, the path-phase errors that still do.  Not real-time code.
"""

from __future__ import annotations

import math

import numpy as np

from lms_core import bank as B
from hil_sim.closed_loop import DEFAULT_MU

#: the configuration ambd ships (daemon.config.AxisConfig's defaults = lms_core.bank's
#: DEFAULT_SETTINGS: sync, μ 0.01) at the operating point of systemd/ambd-sim.yaml
SHIPPED = {"algorithm": B.ALGORITHM_NAMES[int(B.DEFAULT_SETTINGS[B.SET_ALGORITHM])],
           "mu": float(B.DEFAULT_SETTINGS[B.SET_MU]), "rpm": 12000.0, "path_phase_deg": 0.0}
TARGET_DB = 20.0
PANELS = ("att_rpm", "t20_rpm", "att_phase", "t20_phase")


def _values(rows, key):
    return sorted({r[key] for r in rows})


def _nearest_zero(vals):
    return min(vals, key=lambda v: (abs(v), v))


def cell_table(rows, algorithm: str, imbalance: str, yaxis: str, rpms=None):
    """``(mus, ys, att, t20, stable)`` for one algorithm × imbalance: matrices [len(ys), len(mus)]
    (NaN where the grid has no case), over ``yaxis`` ``"rpm"`` (at the phase nearest 0) or
    ``"path_phase_deg"`` (worst over rpm, or over the speeds ``rpms`` only)."""
    sel = [r for r in rows if r["algorithm"] == algorithm and r["imbalance"] == imbalance
           and (rpms is None or r["rpm"] in rpms)]
    if yaxis == "rpm" and sel:
        ph0 = _nearest_zero(_values(sel, "path_phase_deg"))
        sel = [r for r in sel if r["path_phase_deg"] == ph0]
    mus = _values(sel, "mu")
    ys = _values(sel, yaxis)
    att = np.full((len(ys), len(mus)), np.nan)
    t20 = np.full_like(att, np.nan)
    stable = np.full_like(att, np.nan)
    im = {m: i for i, m in enumerate(mus)}
    iy = {y: i for i, y in enumerate(ys)}
    for r in sel:
        j, i = im[r["mu"]], iy[r[yaxis]]
        a, t, s = r["att_min_db"], r["t20_s"], 1.0 if r["stable"] else 0.0
        att[i, j] = a if math.isnan(att[i, j]) else min(att[i, j], a)
        t20[i, j] = t if math.isnan(t20[i, j]) else max(t20[i, j], t)
        stable[i, j] = s if math.isnan(stable[i, j]) else min(stable[i, j], s)
    return mus, ys, att, t20, stable


def _ranges(vals, ok) -> str:
    """``"0.001..0.0316 (6 of 13)"``, runs of consecutive grid values; ``"none"``."""
    runs, cur = [], []
    for v, o in zip(vals, ok):
        if o:
            cur.append(v)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    if not runs:
        return f"none (0 of {len(vals)})"
    txt = ", ".join(f"{r[0]:.3g}" if len(r) == 1 else f"{r[0]:.3g}..{r[-1]:.3g}" for r in runs)
    return f"{txt} ({sum(ok)} of {len(vals)})"


def summary_lines(rows) -> list[str]:
    """The text summary (module docstring); one line per algorithm × imbalance."""
    if not rows:
        return ["sweep: no rows"]
    lines = []
    rpms = _values(rows, "rpm")
    ph0 = _nearest_zero(_values(rows, "path_phase_deg"))
    lines.append(f"mu reaching {TARGET_DB:g} dB (worst axis, worst seed) and stable at every rpm of "
                 f"{', '.join(f'{r:g}' for r in rpms)}, "
                 + ("path as identified:" if ph0 == 0 else f"path-phase error {ph0:g} deg:"))
    for algo in _ordered(_values(rows, "algorithm"), ("sync", "fxlms", "paper")):
        for imb in _ordered(_values(rows, "imbalance"), ("paper", "natural")):
            mus, ys, att, _, stable = cell_table(rows, algo, imb, "rpm")
            if not mus:
                continue
            ok = [bool(np.all(att[:, j] >= TARGET_DB) and np.all(stable[:, j] == 1.0)) for j in range(len(mus))]
            line = f"  {algo:>5} {imb:>7}: mu {_ranges(mus, ok)}"
            speeds = None
            worst = [ys[int(np.nanargmin(att[:, j]))] for j in range(len(mus))]
            if not any(ok):
                # which speed limits it, at the μ that does best there
                jb = int(np.nanargmax(np.nanmin(att, axis=0)))
                line += f"; best mu {mus[jb]:.3g} reaches {np.nanmin(att[:, jb]):.1f} dB, worst at {worst[jb]:g} rpm"
                # speeds where no μ of the grid gets there (e.g. the actuator saturates): the
                # range over the others, still stable at every speed
                never = [i for i in range(len(ys)) if not np.any((att[i] >= TARGET_DB) & (stable[i] == 1.0))]
                if never and len(never) < len(ys):
                    rest = [i for i in range(len(ys)) if i not in never]
                    ok_r = [bool(np.all(att[rest, j] >= TARGET_DB) and np.all(stable[:, j] == 1.0))
                            for j in range(len(mus))]
                    line += (f"; no mu reaches it at {', '.join(f'{ys[i]:g}' for i in never)} rpm; at the "
                             f"other speeds, stable at all: mu {_ranges(mus, ok_r)}")
                    speeds = [ys[i] for i in rest]
            phs = _values([r for r in rows if r["algorithm"] == algo and r["imbalance"] == imb], "path_phase_deg")
            if len(phs) > 1:
                m2, ph, att2, _, _ = cell_table(rows, algo, imb, "path_phase_deg", speeds)
                _, _, _, _, st2 = cell_table(rows, algo, imb, "path_phase_deg")
                jd = _nearest_index(m2, DEFAULT_MU)
                ok2 = [bool(att2[i, jd] >= TARGET_DB and st2[i, jd] == 1.0) for i in range(len(ph))]
                line += (f"; at mu {m2[jd]:.3g}" + (" and those speeds" if speeds is not None else "")
                         + f", path phase error (deg) {_ranges(ph, ok2)}")
            lines.append(line)
    return lines


def _ordered(vals, pref):
    return [v for v in pref if v in vals] + [v for v in vals if v not in pref]


def _nearest_index(vals, v) -> int:
    if v > 0 and all(x > 0 for x in vals):
        return int(np.argmin([abs(math.log(x / v)) for x in vals]))
    return int(np.argmin([abs(x - v) for x in vals]))


def _frac_index(vals, v):
    """Fractional index of ``v`` among the sorted grid ``vals`` (log-interpolated for μ > 0);
    None outside."""
    if len(vals) == 1:
        return 0.0 if v == vals[0] else None
    if not vals[0] <= v <= vals[-1]:
        return None
    logs = vals[0] > 0
    f = (lambda x: math.log(x)) if logs else (lambda x: x)
    for k in range(len(vals) - 1):
        if vals[k] <= v <= vals[k + 1]:
            return k + (f(v) - f(vals[k])) / (f(vals[k + 1]) - f(vals[k]))
    return None


def plot(rows, path, title: str = "") -> dict:
    """Write the maps (module docstring) to ``path`` (PNG); returns ``{"rows": [(algorithm,
    imbalance), ...], "panels": [title, ...], "size_px": (width, height)}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import colors

    combos = [(a, i) for a in _ordered(_values(rows, "algorithm"), ("sync", "fxlms", "paper"))
              for i in _ordered(_values(rows, "imbalance"), ("paper", "natural"))
              if any(r["algorithm"] == a and r["imbalance"] == i for r in rows)]
    if not combos:
        raise ValueError("sweep maps: no rows to plot")
    nr = len(combos)
    dpi = 100
    fig, axs = plt.subplots(nr, 4, figsize=(18, 3.0 * nr + 0.8), dpi=dpi, squeeze=False,
                            layout="constrained")
    all_att = np.array([r["att_min_db"] for r in rows], dtype=float)
    fin = all_att[np.isfinite(all_att)]
    vmax = float(max(TARGET_DB * 2, np.max(fin))) if fin.size else 2 * TARGET_DB
    vmin = float(min(0.0, np.min(fin))) if fin.size else 0.0
    tt = np.array([r["t20_s"] for r in rows], dtype=float)
    tfin = tt[np.isfinite(tt)]
    tmax = float(np.max(tfin)) if tfin.size else 1.0
    att_norm = colors.TwoSlopeNorm(vmin=min(vmin, -1e-6), vcenter=0.0, vmax=vmax) if vmin < 0 \
        else colors.Normalize(vmin=0.0, vmax=vmax)
    cmap_att = plt.get_cmap("viridis").with_extremes(bad="0.8")
    cmap_t = plt.get_cmap("magma_r").with_extremes(bad="0.8")
    titles = []
    for ri, (algo, imb) in enumerate(combos):
        for ci, (yaxis, what) in enumerate((("rpm", "att"), ("rpm", "t20"), ("path_phase_deg", "att"),
                                             ("path_phase_deg", "t20"))):
            ax = axs[ri, ci]
            mus, ys, att, t20, stable = cell_table(rows, algo, imb, yaxis)
            if what == "att":
                data = np.ma.masked_invalid(att)
                im = ax.imshow(data, origin="lower", aspect="auto", cmap=cmap_att, norm=att_norm,
                               interpolation="nearest")
            else:
                data = np.ma.masked_invalid(np.where(np.isfinite(t20), t20, np.nan))
                im = ax.imshow(data, origin="lower", aspect="auto", cmap=cmap_t, vmin=0.0, vmax=tmax,
                               interpolation="nearest")
                for (i, j), t in np.ndenumerate(t20):
                    if not np.isfinite(t):
                        ax.text(j, i, "never", ha="center", va="center", fontsize=5, color="0.35")
            fig.colorbar(im, ax=ax, pad=0.01, fraction=0.06).ax.tick_params(labelsize=7)
            # stable/unstable boundary and unstable cells
            st = np.nan_to_num(stable, nan=1.0)
            if 0.0 < st.mean() < 1.0 and min(st.shape) >= 2:
                ax.contour(np.arange(st.shape[1]), np.arange(st.shape[0]), st, levels=[0.5],
                           colors="k", linewidths=1.6)
            for (i, j), s in np.ndenumerate(stable):
                if s == 0.0:
                    ax.plot(j, i, marker="x", color="red", ms=5, mew=1.2)
            xm = _frac_index(mus, DEFAULT_MU)
            if xm is not None:
                ax.axvline(xm, color="w", ls="--", lw=1.0)
                ax.axvline(xm, color="k", ls=(0, (2, 4)), lw=0.8)
            phs = _values([r for r in rows if r["algorithm"] == algo and r["imbalance"] == imb],
                          "path_phase_deg")
            ph0 = _nearest_zero(phs)
            if algo == SHIPPED["algorithm"] and (yaxis != "rpm" or ph0 == SHIPPED["path_phase_deg"]):
                xs = _frac_index(mus, SHIPPED["mu"])
                ys_ = _frac_index(ys, SHIPPED[yaxis])
                if xs is not None and ys_ is not None:
                    ax.plot(xs, ys_, marker="*", ms=13, color="gold", mec="k", mew=0.8, ls="none")
            step = max(1, math.ceil(len(mus) / 7))
            ax.set_xticks(range(0, len(mus), step))
            ax.set_xticklabels([f"{m:.0e}" if m > 0 else "0" for m in mus[::step]], fontsize=7)
            ystep = max(1, math.ceil(len(ys) / 8))
            ax.set_yticks(range(0, len(ys), ystep))
            ax.set_yticklabels([f"{y:g}" for y in ys[::ystep]], fontsize=7)
            ax.set_xlabel("μ", fontsize=8)
            ax.set_ylabel("rpm" if yaxis == "rpm" else "path phase error (deg)", fontsize=8)
            if yaxis == "rpm":
                where = f"phase err {ph0:g}°"
            else:
                where = "worst over rpm"
            t = (f"{algo}, {imb}: " + ("attenuation (dB)" if what == "att" else "time to 20 dB (s)")
                 + f", {where}")
            ax.set_title(t, fontsize=8)
            titles.append(t)
    fig.suptitle(title or ("amb-hil sweep: attenuation = worst LMS axis and seed (dB), time to 20 dB = "
                           "worst seed (s); black line = stable/unstable boundary, × unstable; dashed = "
                           f"default μ {DEFAULT_MU:g}; ★ = shipped config ({SHIPPED['algorithm']}, "
                           f"μ {SHIPPED['mu']:g}, {SHIPPED['rpm']:g} rpm, path as identified)"), fontsize=10)
    fig.savefig(path, dpi=dpi)
    w, h = fig.canvas.get_width_height()
    plt.close(fig)
    return {"rows": combos, "panels": titles, "size_px": (w, h)}
