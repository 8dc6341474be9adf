"""The hard-loop process: set-up, then :class:`daemon.hardloop._HardLoop` until stopped.

Started by the supervisor with the ``spawn`` multiprocessing context, so it shares no
interpreter (no GIL) with the supervisor's threads.  :func:`loop_main` attaches the shared-memory
blocks, builds and warms the bank (and the identifier), takes the first parameter block,
applies the real-time settings, probes the host's wake-up latency, opens and arms the driver,
reports ready (or the error) over the start-up pipe, and runs the loop; a crash writes zero and
reports it.  The steps of the loop, what counts as loss and what as lateness: :mod:`daemon.hardloop`.
The parameter vector's layout (:func:`param_layout`) is shared with the supervisor
(:mod:`daemon.params`).

Imports: :mod:`daemon.hardloop`, :mod:`daemon.loop_record`, :mod:`daemon.shm`,
:mod:`daemon.rt`, :mod:`daemon.timing`, :mod:`daemon.hostprobe` and :mod:`daemon.identify`
(at start-up), ``drivers`` and ``lms_core``; not RT.
"""

from __future__ import annotations

import os
import time
import traceback

import numpy as np

from daemon import rt, shm, timing
from daemon.hardloop import N_AXES, _HardLoop, deadlines_apply
from daemon.loop_record import _warm_post_tick
from daemon.shm import LS_FAILED, LS_WARMING
from drivers import sample as S

__all__ = ["N_AXES", "deadlines_apply", "loop_main", "param_layout", "build_bank",
           "horizon_periods"]

# parameter block layout (float64): bank settings [4, N_SETTINGS], then per-axis reset counters

def param_layout(n_settings: int) -> tuple[int, int]:
    """(offset of the reset counters, total length) of the parameter vector."""
    return N_AXES * n_settings, N_AXES * n_settings + N_AXES + 4



def horizon_periods(cfg) -> int:
    """The prediction horizon in periods for ``loop.horizon_ms`` at ``fs`` (4 .. 255)."""
    return max(S.AHEAD, min(254, int(round(cfg.loop.horizon_ms * 1e-3 * cfg.fs))))


def bank_horizon(horizon: int) -> int:
    """The horizon to ask of the bank for a prediction horizon of ``horizon`` periods
    (:func:`horizon_periods`): the rows alternate between lead 1 and lead H-3 (rows up to
    n+H), so after a near command a stall is covered for H-1 periods; one more than the
    horizon is asked (at most the bank's ``MAX_HORIZON``), the four-period look-ahead at
    least."""
    from lms_core import bank as B
    return min(B.MAX_HORIZON, horizon + 1) if horizon > S.AHEAD else S.AHEAD


def build_bank(cfg, path=None):
    """The lms_core bank for ``cfg`` (allocates; not RT).  ``path``: a secondary-path JSON file
    (the supervisor passes ``lms.secondary_path_file`` once it has checked it loads), else the
    shipped default."""
    from lms_core.bank import Bank
    return Bank(fs=cfg.fs, taps=cfg.axes["1x"].taps, rpm_min=cfg.safety.rpm_min,
                rpm_max=cfg.safety.rpm_max, loss_periods=cfg.safety.tach_loss_periods,
                path=path)


def loop_main(cfg, names: dict, conn) -> int:
    """Entry point of the hard-loop process.  ``names``: shared-memory block names and sizes;
    ``conn``: the start-up pipe (one message: ``("ready", info)`` or ``("error", text)``)."""
    status = shm.LoopStatus.attach(names["status"])
    st = status.ints
    st[shm.S_PID] = os.getpid()
    st[shm.S_STATE] = LS_WARMING
    drv = None
    try:
        ring = shm.TelemetryRing.attach(names["ring"], names["ring_records"])
        params = shm.ParamBlock.attach(names["params"], names["params_len"])
        import drivers
        from lms_core import bank as B
        from lms_core import tach as T

        bank = build_bank(cfg, names.get("path_file"))
        horizon = horizon_periods(cfg)
        bank.set_horizon(bank_horizon(horizon))
        st[shm.S_HORIZON] = horizon
        bank.warmup()
        ident = None
        if names.get("ident"):     # secondary-path identification (daemon/identify.py)
            from daemon import identify as I
            iblk = I.IdentBlock.attach(names["ident"], names["ident_ticks"])
            ident = (iblk, I.build_identifier(cfg, iblk))
            I.warm_identifier(ident[1])
        timing.warmup()
        shm.warmup()
        status_cols = (B.ST_STATE, B.ST_FAULT, B.ST_DISP_RUNOUT_V, B.ST_WEIGHT_NORM)
        tach_cols = (T.TS_RPM, T.TS_ANGLE, T.TS_STATE)

        _warm_post_tick(bank, ring, status, status_cols, tach_cols)
        n_set = B.N_SETTINGS
        roff, plen = param_layout(n_set)
        pbuf = np.zeros(plen)
        end = time.monotonic() + 5.0
        while not params.try_load(pbuf):        # the supervisor published the first block
            if time.monotonic() > end:
                raise RuntimeError("no initial parameter block from the supervisor within 5 s")
            time.sleep(0.001)
        settings = pbuf[:roff].reshape(N_AXES, n_set)
        bank.apply(settings)
        resets = pbuf[roff:roff + N_AXES]
        applied_resets = resets.copy()
        params.ack()

        rt_flags, warnings = rt.apply(cfg.loop.priority, cfg.loop.affinity, cfg.loop.mlockall)
        st[shm.S_RT_FLAGS] = rt_flags
        host = None
        if cfg.loop.probe_host_s > 0:
            # the host's own wake-up latency, as cyclictest measures it, at this loop's priority
            # (before the driver opens: the board's samples would queue meanwhile)
            from daemon import hostprobe
            host = hostprobe.probe(cfg.loop.probe_host_s, 1.0 / cfg.fs, cfg.loop.priority,
                                   mlock=False)
            host["horizon_ms"] = round(horizon * 1e3 / cfg.fs, 3)
            host["covers"], host["message"] = hostprobe.horizon_covers(host, horizon / cfg.fs)
        kwargs = cfg.driver_kwargs()
        factory = names.get("driver_factory")
        if factory:   # "module:callable" building a driver from the same keywords (tests)
            import importlib
            mod, _, fn = factory.partition(":")
            drv = getattr(importlib.import_module(mod), fn)(**kwargs)
            drv.open()
        else:
            drv = drivers.open_driver(cfg.driver.kind, **kwargs)
        drv.arm()
        policy = rt.current_policy()
        conn.send(("ready", {"pid": os.getpid(), "warnings": warnings, "rt_flags": rt_flags,
                             "policy": policy[0], "priority": policy[1], "host": host}))
    except BaseException as exc:  # noqa: BLE001 - reported to the supervisor, then exit
        st[shm.S_STATE] = LS_FAILED
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}",
                       traceback.format_exc(limit=6)))
        except Exception:
            pass
        if drv is not None:
            try:
                drv.close()
            except Exception:
                pass
        return 1
    try:
        _run(cfg, drv, bank, params, pbuf, settings, resets, applied_resets, ring, status,
             status_cols, tach_cols, ident)
        for seg in (ring, params, status) + ((ident[0],) if ident else ()):
            seg.close()
    except BaseException as exc:  # noqa: BLE001
        st[shm.S_STATE] = LS_FAILED
        try:
            drv.write(np.zeros(4))
        except Exception:
            pass
        try:
            conn.send(("error", f"loop crashed: {type(exc).__name__}: {exc}",
                       traceback.format_exc(limit=6)))
        except Exception:
            pass
        try:
            drv.close()
        except Exception:
            pass
        return 1
    return 0



def _run(cfg, drv, bank, params, pbuf, settings, resets, applied_resets, ring, status,
         status_cols, tach_cols, ident=None):
    _HardLoop(cfg, drv, bank, params, pbuf, settings, resets, applied_resets, ring, status,
              status_cols, tach_cols, ident).run()

