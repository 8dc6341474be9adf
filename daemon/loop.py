"""The hard-loop process: driver read → parameter pickup → ``bank.tick`` → driver write →
telemetry → timing.  Started by the supervisor with the ``spawn`` multiprocessing context, so it
shares no interpreter (no GIL) with the supervisor's threads.

Per tick (driver-clocked, the default): wait for the driver's next sample (``read(...,
latest=True)``: after an overrun only the newest buffered sample is kept — skip ahead, never
burst) → take a newly published parameter block if there is one (seqlock, never waits) →
``bank.step()`` (= ``bank.tick(bank.sample, bank.out)``; the driver reads into ``bank.sample``) → ``driver.write(out, bank.ahead, bank.rot)`` (the correction, its
predictions for the next four periods, which the board applies over a period whose command is
late, and the 1× rotation per period, with which it continues past them and fades the
correction out on a watchdog trip: docs/protocol.md) → acknowledge the parameter block → one
telemetry record into the shared ring and the three timing histograms (one jitted call).
Timer-clocked: the same after an absolute deadline (sleep, then spin the last ``spin_us``); a
deadline already more than a period past is skipped (counted), never caught up in a burst.

Loss of samples (a read that times out after ``safety.sample_timeout_s``): the correction goes to
zero at once (a zero command is written), the weights freeze (the bank is not stepped), the
event is counted and the status block says ``safe``.  When samples return the tach is re-acquired
and the correction fades back in from zero (the bank's fade, once the tach locks again), and the
board watchdog is re-armed if it tripped.  Board sequence gaps (samples the loop never saw) are
counted; the bank's tach clock, which advances one period per tick, is kept in step by ticking it
over the missing samples with the last sample held (nothing is written for them; at most 10 ms,
a longer gap re-acquires the tach and fades the correction back in).  Link degradation (board
sequence gaps or bad frames above ``safety.max_seq_gaps_per_s`` / ``safety.max_bad_frame_rate``
over one second) holds the bank for the next second (``Bank.set_hold``): the weights freeze and
the correction fades out over ``fade_s`` (an abrupt zero kicks the rotor as hard as a wrong
command), then fades back in with the same weights when the hold ends.

Timing (ns, ``time.monotonic_ns``): *wake latency* = wake-up − the sample's expected instant
(timer: the deadline; driver: the board timestamp mapped onto the host clock by the earliest
arrival seen, so it is the jitter above the best case); *compute* = parameter pickup +
``bank.tick``; *io latency* = sample in → output written.  A *deadline miss* is an output
written after the next sample was due.

The loop never logs, allocates no arrays per tick and takes no locks; everything it has to say
goes through :mod:`daemon.shm` (and the start-up report over a pipe).
"""

from __future__ import annotations

import math
import os
import time
import traceback

import numpy as np
from numba import njit

from daemon import rt, shm, timing
from daemon.shm import (LS_FAILED, LS_SAFE, LS_STOPPED, LS_STOPPING, LS_TICKING, LS_WARMING,
                        R_ANGLE, R_BSEQ, R_COMPUTE_NS, R_CONTROL, R_CORR, R_FAULT, R_FLAGS,
                        R_IO_NS, R_MONO_NS, R_RPM, R_RUNOUT, R_SENSOR, R_STATE, R_T, R_TACH,
                        R_TACH_STATE, R_TICK, R_WAKE_NS, R_WNORM, R_WSEQ, R_WSEQ_END, REC_LEN)
from drivers import sample as S

# parameter block layout (float64): bank settings [4, N_SETTINGS], then per-axis reset counters
N_AXES = 4


def param_layout(n_settings: int) -> tuple[int, int]:
    """(offset of the reset counters, total length) of the parameter vector."""
    return N_AXES * n_settings, N_AXES * n_settings + N_AXES + 4


# --- per-tick bookkeeping in one jitted call ------------------------------------------------

@njit(cache=True)
def _post_tick(data, w, sample, out, status, tach, hc, hs, tick, wake, comp, io, flags, mono,
               st_state, st_fault, st_runout, st_wnorm, ts_rpm, ts_angle, ts_state):
    """Write the telemetry record for this tick into ring slot ``w`` and add the three timings
    to the histograms.  RT-safe (no allocation)."""
    row = data[w & (data.shape[0] - 1)]
    row[R_WSEQ_END] = -1.0
    row[R_WSEQ] = w
    row[R_TICK] = tick
    row[R_BSEQ] = sample[S.SEQ]
    row[R_T] = sample[S.T]
    for i in range(4):
        row[R_SENSOR + i] = sample[S.SENSOR + i]
        row[R_CONTROL + i] = sample[S.CONTROL + i]
        row[R_CORR + i] = out[i]
        row[R_STATE + i] = status[i, st_state]
        row[R_FAULT + i] = status[i, st_fault]
        row[R_RUNOUT + i] = status[i, st_runout]
        row[R_WNORM + i] = status[i, st_wnorm]
    row[R_TACH] = sample[S.TACH]
    row[R_RPM] = tach[ts_rpm]
    row[R_ANGLE] = tach[ts_angle]
    row[R_TACH_STATE] = tach[ts_state]
    row[R_WAKE_NS] = wake
    row[R_COMPUTE_NS] = comp
    row[R_IO_NS] = io
    row[R_FLAGS] = flags
    row[R_MONO_NS] = mono
    row[R_WSEQ_END] = w
    timing.hist_add(hc[0], hs[0], wake)
    timing.hist_add(hc[1], hs[1], comp)
    timing.hist_add(hc[2], hs[2], io)


def _warm_post_tick(bank, ring, status, status_cols, tach_cols):
    """Compile ``_post_tick`` for exactly the array types the loop passes (the bank's status
    is a strided view: a warm-up on other layouts would leave a compile inside the loop)."""
    data = np.zeros_like(ring.data[:4])
    hc = np.zeros_like(status.hist_counts)
    hs = np.zeros_like(status.hist_stats)
    smp = S.new_sample()
    out = S.new_command()
    for w in range(5):
        _post_tick(data, w, smp, out, bank.status, bank.tach_status, hc, hs, w, 1000.0, 2000.0,
                   3000.0, 0.0, 1.0, *status_cols, *tach_cols)
    timing.hist_add(status.hist_counts[0].copy(), status.hist_stats[0].copy(), 1.0)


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
                             "policy": policy[0], "priority": policy[1]}))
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
    from lms_core.bank import ST_FADE
    # secondary-path identification (daemon/identify.py): requests, the probe, path swaps
    from daemon import identify as I
    ihdr = ident[0].hdr if ident else np.zeros(I.N_HDR, dtype=np.int64)
    ipath = ident[0].path if ident else None
    idf = ident[1] if ident else None
    id_seq = int(ihdr[I.H_REQ])          # requests before this loop started are not runs
    id_on = False
    path_seq = int(ihdr[I.H_PATH_SEQ])
    h_req, h_pseq = I.H_REQ, I.H_PATH_SEQ
    probe = S.new_command()
    st = status.ints
    hc = status.hist_counts
    hs = status.hist_stats
    ring_data = ring.data
    ring_hdr = ring.hdr
    sample = bank.sample      # the driver reads straight into the bank's own buffer ...
    prev = S.new_sample()
    held = S.new_sample()
    out = bank.out            # ... and bank.step() writes its output here (one argument: cheaper)
    zero = S.new_command()
    max_catchup = max(1, int(cfg.fs * 0.01))    # replay at most 10 ms of held input
    bstatus = bank.status
    btach = bank.tach_status
    step = bank.step
    read = drv.read
    write = drv.write
    try_load = params.try_load
    mono = time.monotonic_ns
    period_ns = int(round(1e9 / cfg.fs))
    timeout_s = cfg.safety.sample_timeout_s
    timer = cfg.loop.clocking == "timer"
    spin_ns = int(cfg.loop.spin_us * 1000)
    decim = cfg.telemetry.decimation
    fs_ticks = max(1, int(round(cfg.fs)))
    max_gaps = cfg.safety.max_seq_gaps_per_s
    max_bad_rate = cfg.safety.max_bad_frame_rate
    tripped_bit = S.FLAG_WATCHDOG_TRIPPED
    armed_bit = S.FLAG_WATCHDOG_ARMED
    rearm_ticks = max(1, int(cfg.fs * 0.005))
    rearm_at = 0
    sc0, sc1, sc2, sc3 = status_cols
    tc0, tc1, tc2 = tach_cols

    tick = 0
    w = int(ring_hdr[shm.T_WRITE])
    anchor = None            # driver clocking: host ns - board ns of the earliest arrival
    last_bseq = -1
    safe = False             # no samples
    hold_until = 0           # link degraded: hold (fade out, weights frozen) until this tick
    hold_on = False          # the bank's hold flag as last set
    ahead = bank.ahead       # the bank's predictions, sent with every command (protocol v2) ...
    rot = bank.rot           # ... with cos(ω·dt): the board continues past them and fades on a trip
    wire_prev = 0            # the driver's count of sequence numbers that never arrived
    bad_prev = 0
    in_prev = 0
    k_timer = 0
    t_timer = 0
    deadline = 0
    start_ns = mono()
    st[shm.S_START_NS] = start_ns
    st[shm.S_STATE] = LS_TICKING
    next_health = fs_ticks

    while st[shm.S_STOP] == 0:
        if timer:
            deadline = start_ns + k_timer * period_ns
            now = mono()
            if now > deadline + period_ns:                 # overrun: skip ahead, never burst
                skipped = (now - deadline) // period_ns
                k_timer += skipped
                st[shm.S_OVERRUNS] += skipped
                deadline = start_ns + k_timer * period_ns
            wait = deadline - spin_ns - mono()
            if wait > 0:
                time.sleep(wait * 1e-9)
            while mono() < deadline:
                pass
            t_timer = mono()            # the wake-up the timer latency is measured at
            k_timer += 1
        ok = read(sample, timeout_s, True)
        t_wake = mono()
        st[shm.S_ALIVE_NS] = t_wake
        if not ok:
            # loss of samples: correction zero now, weights frozen (the bank is not stepped)
            st[shm.S_TIMEOUT_TICKS] += 1
            if not safe:
                safe = True
                st[shm.S_SAMPLE_LOSS] += 1
                st[shm.S_SAFE] = 1
                st[shm.S_STATE] = LS_SAFE
            if id_on:                 # the probe record has a hole: abort the identification
                id_on = False
                ihdr[I.H_ABORT_WHY] = 1
                ihdr[I.H_ABORT] = id_seq
            try:
                write(zero)
            except Exception:
                pass
            if try_load(pbuf):        # keep the control path answering while safe
                bank.apply(settings)
                for a in range(N_AXES):
                    if resets[a] != applied_resets[a]:
                        bank.reset(a)
                        applied_resets[a] = resets[a]
                params.ack()
            continue
        flags = 0
        holding = hold_until > tick
        if holding != hold_on:
            # a degraded link: the bank fades the correction out over fade_s and freezes the
            # weights (no abrupt zero: that is a kick of its own); when the hold ends it fades
            # back in with the weights it had
            bank.set_hold(holding)
            hold_on = holding
        if safe:
            # samples are back: re-acquire the tach, fade the correction in from zero (the
            # bank's own fade starts again once its tach locks)
            last_bseq = -1
            anchor = None
            safe = False
            bank.reset_tach()
            bstatus[:, ST_FADE] = 0.0
            st[shm.S_SAFE] = 1 if holding else 0
            st[shm.S_STATE] = LS_TICKING
        fl = sample[S.FLAGS]
        if fl == fl:
            if int(fl) & tripped_bit:
                # the board watchdog tripped (its outputs fade to zero): re-arm it, and fade
                # the correction back in from zero rather than stepping it back on
                drv.arm()
                bstatus[:, ST_FADE] = 0.0
            elif not int(fl) & armed_bit and tick >= rearm_at:
                # the board is not armed at all (it restarted: a power cycle, a crashed
                # bench) and discards every correction: arm it (at most every 5 ms)
                drv.arm()
                bstatus[:, ST_FADE] = 0.0
                rearm_at = tick + rearm_ticks
        bseq = sample[S.SEQ]
        missing = 0
        if last_bseq >= 0:
            d = (int(bseq) - last_bseq) & 0xFFFFFFFF
            if 1 < d < 0x80000000:
                missing = d - 1
                st[shm.S_SEQ_GAPS] += missing
                if not timer:
                    st[shm.S_OVERRUNS] += missing
                flags |= shm.F_SEQ_GAP
                if id_on:
                    ihdr[I.H_GAPS] += missing
        last_bseq = int(bseq)
        tb = int(sample[S.T] * 1e9)
        if timer:
            expected = deadline
            wake_ns = t_timer - deadline
        else:
            off = t_wake - tb
            if anchor is None or off < anchor:
                anchor = off
            expected = anchor + tb
            wake_ns = t_wake - expected
        t0 = mono()
        newp = try_load(pbuf)
        if newp:
            bank.apply(settings)
            for a in range(N_AXES):
                if resets[a] != applied_resets[a]:
                    bank.reset(a)
                    applied_resets[a] = resets[a]
            flags |= shm.F_PARAM_NEW
        if ihdr[h_req] != id_seq:       # identification requested: start the probe here
            id_seq = int(ihdr[I.H_REQ])
            if idf is not None:
                idf.restart()
                ihdr[I.H_GAPS] = 0
                ihdr[I.H_PROGRESS] = 0
                id_on = True
        if ihdr[h_pseq] != path_seq:    # a new secondary-path table: swap it in here
            path_seq = int(ihdr[I.H_PATH_SEQ])
            if ipath is not None:
                I.swap_path(bank, ipath, int(ihdr[I.H_PATH_LEN]))
            ihdr[I.H_PATH_ACK] = path_seq
        if holding:
            # degraded link: the bank is held (above); it still ticks so the correction fades
            # out smoothly and the predictions stay in step
            flags |= shm.F_SAFE
            if id_on:
                id_on = False
                ihdr[I.H_ABORT_WHY] = 2
                ihdr[I.H_ABORT] = id_seq
        if missing:
            # The bank's tach clock advances one period per tick: over missing samples
            # hold the last one (ZOH of the input) so the rotor angle stays in step —
            # internal state only, nothing is written for them.  A long gap re-acquires.
            if missing <= max_catchup:
                held[:] = sample
                sample[:] = prev
                for _ in range(missing):
                    step()
                sample[:] = held
            else:
                bank.reset_tach()
                bstatus[:, ST_FADE] = 0.0
        step()
        prev[:] = sample
        if id_on:
            # the probe on top of the (faded-out) balancer output
            idf.tick(sample, probe)
            np.add(out, probe, out)
            ihdr[I.H_PROGRESS] = idf._k
            if idf._k >= idf.n_ticks:
                id_on = False
                ihdr[I.H_DONE] = id_seq
            elif ihdr[I.H_CANCEL] == id_seq:
                id_on = False
                ihdr[I.H_ABORT_WHY] = 3
                ihdr[I.H_ABORT] = id_seq
        t1 = mono()
        write(out, ahead, rot)
        t2 = mono()
        if newp:
            params.ack()
        if t2 > expected + period_ns:
            st[shm.S_DEADLINE_MISSES] += 1
            flags |= shm.F_DEADLINE_MISS
        if tick % decim == 0:
            _post_tick(ring_data, w, sample, out, bstatus, btach, hc, hs, tick,
                       float(wake_ns), float(t1 - t0), float(t2 - t_wake), float(flags),
                       float(t_wake), sc0, sc1, sc2, sc3, tc0, tc1, tc2)
            w += 1
            ring_hdr[shm.T_WRITE] = w
        else:
            timing.hist_add(hc[0], hs[0], float(wake_ns))
            timing.hist_add(hc[1], hs[1], float(t1 - t0))
            timing.hist_add(hc[2], hs[2], float(t2 - t_wake))
        tick += 1
        st[shm.S_TICKS] = tick
        st[shm.S_HEARTBEAT_NS] = t2
        if tick >= next_health:
            # about once per second: driver health into the status block; link-quality check
            next_health = tick + fs_ticks
            h = drv.health()
            fin = h.get("frames_in", 0)
            fbad = h.get("frames_bad", 0)
            st[shm.S_FRAMES_IN] = fin
            st[shm.S_FRAMES_BAD] = fbad
            wire = h.get("seq_gaps", 0)
            st[shm.S_DRV_SEQ_GAPS] = wire
            d_wire = wire - wire_prev
            wire_prev = wire
            d_in = fin - in_prev
            d_bad = fbad - bad_prev
            in_prev, bad_prev = fin, fbad
            rate = d_bad / max(1, d_in + d_bad)
            # link quality: samples lost on the wire, not the ones this loop skipped after a
            # late wake-up (those arrived; the board bridged their periods with the look-ahead)
            if d_wire > max_gaps or (d_bad > 0 and rate > max_bad_rate):
                hold_until = tick + fs_ticks
                st[shm.S_LINK_HOLDS] += 1
                st[shm.S_SAFE] = 1
            elif hold_until <= tick:
                st[shm.S_SAFE] = 0
    # stop: outputs to zero, disarm, close
    st[shm.S_STATE] = LS_STOPPING
    try:
        write(zero)
    except Exception:
        pass
    try:
        h = drv.health()
        st[shm.S_FRAMES_IN] = h.get("frames_in", 0)
        st[shm.S_FRAMES_BAD] = h.get("frames_bad", 0)
        st[shm.S_DRV_SEQ_GAPS] = h.get("seq_gaps", 0)
        drv.close()
    except Exception:
        pass
    st[shm.S_STATE] = LS_STOPPED
