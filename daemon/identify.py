"""Secondary-path identification on the running daemon (``ambctl identify``).

The work is split so the hard loop stays real-time safe:

* the **loop** holds an :class:`lms_core.identify.Identifier` built at start-up whose record
  buffer is a view of the shared-memory :class:`IdentBlock`; on a request (a sequence number the
  supervisor writes into the block's header) it restarts it at a tick boundary and, tick by
  tick, adds the probe to the bank's output (one jitted call per tick, no allocation).  When
  the schedule is done it says so in the header; a loss of samples or a link hold aborts the
  run (also in the header).
* the **supervisor** (:class:`Identification`) checks the preconditions, fades the balancer out
  (all axes disabled), asks for the run, waits, fits the record with ``Identifier.result``
  (numpy, in the supervisor process), saves the documented JSON file
  (``lms.secondary_path_file``), and hands the new table to the loop: its flat form
  (``SecondaryPath.to_flat``) goes into the block and the loop copies it into the bank's path
  region at a tick boundary (:func:`swap_path`, no allocation), then acknowledges.  The axes
  that were enabled are enabled again.

:class:`Identification` owns the block, the one-at-a-time lock, whether a run is going on and
its phase (``status.identify``), the secondary-path file the bank runs with and, when the
shipped table does not fit the loop's rate, why the LMS may not be enabled.

May import: daemon.shm, daemon.config (``AXES``), daemon.errors, lms_core (the identifier, the
path table, the bank's path capacity, tach states), drivers.sample (warm-up only).  The loop process imports this module too: nothing here imports
the rest of the supervisor (it is handed the ``Settings``, ``Lifecycle`` and ``Monitor``).

Not RT-safe except where marked.
"""

from __future__ import annotations

import math
import os
import threading
import time

import numpy as np
import structlog

from daemon import shm
from daemon.config import AXES
from daemon.errors import ControlError
from lms_core.bank import MAX_PATH_FREQS
from lms_core.identify import REC_WIDTH, Identifier, default_grid
from lms_core.path import SecondaryPath
from lms_core.tach import TACH_LOCKED, TACH_STATE_NAMES

log = structlog.get_logger("ambd")

# header words (int64)
H_REQ = 0         # supervisor -> loop: sequence number of the requested run
H_DONE = 1        # loop -> supervisor: sequence number of the last finished run
H_ABORT = 2       # loop -> supervisor: sequence number of the last aborted run
H_PROGRESS = 3    # loop: ticks recorded in the current run
H_GAPS = 4        # loop: board samples missing during the current run
H_PATH_SEQ = 5    # supervisor -> loop: sequence number of the published path table
H_PATH_LEN = 6    # supervisor -> loop: length of the flat path table
H_PATH_ACK = 7    # loop -> supervisor: path table sequence the bank runs with
H_ABORT_WHY = 8   # loop: 1 = samples lost, 2 = link degraded, 3 = cancelled
H_CANCEL = 9      # supervisor -> loop: sequence number of a run to stop now
N_HDR = 16

ABORT_REASONS = {1: "samples were lost (the loop went to its safe state)",
                 2: "the link degraded (sequence gaps or bad frames)",
                 3: "cancelled by the daemon"}


def identifier_kwargs(cfg) -> dict:
    """The Identifier settings for ``cfg.lms`` (the loop and the supervisor build the same)."""
    lm = cfg.lms
    return {"fs": cfg.fs, "freq_hz": default_grid(cfg.fs, lm.identify_points,
                                                  lm.identify_fmin_hz),
            "amplitude": lm.identify_amplitude_v}


def path_flat_len() -> int:
    from lms_core.bank import MAX_PATH_FREQS
    from lms_core.path import MAX_FIR, flat_len
    return flat_len(MAX_PATH_FREQS, MAX_FIR)


class IdentBlock(shm._Segment):
    """Header, the probe record ``float64[ticks, REC_WIDTH]`` and a flat path table."""

    def __init__(self, ticks: int, name: str | None = None, create: bool = True):
        plen = path_flat_len()
        nbytes = N_HDR * 8 + ticks * REC_WIDTH * 8 + plen * 8
        super().__init__(nbytes, name, create)
        self.hdr = self._view(np.int64, 0, (N_HDR,))
        self.data = self._view(np.float64, N_HDR * 8, (ticks, REC_WIDTH))
        self.path = self._view(np.float64, N_HDR * 8 + ticks * REC_WIDTH * 8, (plen,))
        self.ticks = ticks

    @classmethod
    def attach(cls, name: str, ticks: int) -> "IdentBlock":
        return cls(ticks, name=name, create=False)


def build_identifier(cfg, block: IdentBlock | None = None) -> Identifier:
    """The Identifier for ``cfg`` (allocates; not RT), recording into ``block`` if given."""
    return Identifier(buffer=None if block is None else block.data, **identifier_kwargs(cfg))


def swap_path(bank, flat, n: int) -> None:
    """Swap a flat path table (``SecondaryPath.to_flat``, its first ``n`` values) into the bank:
    ``Bank.load_path_flat``.  RT-safe (no allocation); call at a tick boundary."""
    bank.load_path_flat(flat, n)


def warm_identifier(ident: Identifier) -> None:
    """Compile and exercise the probe tick on the loop's own arrays, then re-arm (not RT)."""
    from drivers.sample import new_command, new_sample
    smp = new_sample()
    out = new_command()
    for _ in range(min(8, ident.n_ticks)):
        ident.tick(smp, out)
    ident.restart()


class Identification:
    """The supervisor's side of ``identify`` (see the module): start-up set-up, the run, its
    status.  One run at a time; it blocks its caller (a control thread) until done."""

    def __init__(self, settings, life, monitor):
        self._settings = settings
        self._life = life
        self._monitor = monitor
        self._loop_cfg = settings.cfg            # the config the loop (and its probe) runs with
        self.block: IdentBlock | None = None
        self._busy = threading.Lock()            # one identification at a time
        self.running = False                     # the balancer is held faded out
        self.phase: str | None = None            # status.identify: fading/probing/fitting/loading
        self.path_file: str | None = None        # the table the bank runs with (None: shipped)
        self.path_mismatch: str | None = None    # why the LMS may not be enabled (path fs)

    # ------------------------------------------------------------------ start-up
    def setup(self) -> dict:
        """Start-up: the identification block (sized for ``lms``'s probe schedule) and the
        secondary-path file the bank starts with (``lms.secondary_path_file`` if it exists and
        loads, else the shipped table).  Returns the names the loop needs."""
        cfg = self._loop_cfg
        kw = identifier_kwargs(cfg)
        ticks = Identifier.ticks_for(kw["fs"], kw["freq_hz"])
        self.block = IdentBlock(ticks)
        out = {"ident": self.block.name, "ident_ticks": ticks}
        pf = cfg.secondary_path_file()
        if os.path.exists(pf):
            try:
                sp = SecondaryPath.load(pf)
                if sp.fs_hz is not None and abs(sp.fs_hz - cfg.fs) > 1e-9 * cfg.fs:
                    raise ValueError(f"identified at fs {sp.fs_hz:g} Hz, the loop runs at "
                                     f"{cfg.fs:g} Hz")
                self.path_file = pf
                out["path_file"] = pf
                log.info("secondary_path", path=pf, frequencies=int(sp.freq_hz.size))
            except Exception as exc:  # noqa: BLE001 - a bad state file must not stop the daemon
                log.error("secondary_path_unusable", path=pf, reason=str(exc),
                          using="the shipped lms_core/secondary_path.json")
        if self.path_file is None:
            shipped = SecondaryPath.default()
            if shipped.fs_hz is not None and abs(shipped.fs_hz - cfg.fs) > 1e-9 * cfg.fs:
                # the path's phase includes the ZOH delay at its own rate: the balancer would
                # adapt against the wrong phase and diverge; refuse to switch it on
                self.path_mismatch = (
                    f"the shipped secondary-path table was identified at fs {shipped.fs_hz:g} Hz "
                    f"and the loop runs at {cfg.fs:g} Hz; identify the path at this rate first "
                    f"(`ambctl identify`, or `python -m hil_sim.identify --fs {cfg.fs:g} --out "
                    f"FILE` and lms.secondary_path_file: FILE)")
                log.error("secondary_path_fs_mismatch", reason=self.path_mismatch)
        return out

    def close(self) -> None:
        """Free the block (after the loop stopped)."""
        if self.block is not None:
            self.block.close()
            self.block.unlink()
            self.block = None

    def status(self) -> dict:
        """``status.identify``: whether an identification runs, its phase and the probe ticks
        the loop has recorded (its own count, ``H_PROGRESS``) of the schedule's total."""
        blk, phase = self.block, self.phase
        if blk is None:
            return {"running": False, "phase": None, "ticks": 0, "ticks_total": 0,
                    "probe_s": None}
        done = {"probing": int(blk.hdr[H_PROGRESS]), "fitting": blk.ticks,
                "loading": blk.ticks}.get(phase, 0)
        return {"running": phase is not None, "phase": phase, "ticks": min(done, blk.ticks),
                "ticks_total": blk.ticks, "probe_s": round(blk.ticks / self._loop_cfg.fs, 3)}

    # ------------------------------------------------------------------ a run
    def identify(self, who: dict) -> dict:
        """Run the secondary-path identification on the running rig and store it (blocks until
        done).  One at a time; refused without a locked tach at a non-zero speed.  ``who``: the
        log fields naming the peer."""
        if self.block is None:
            raise ControlError("identify: this daemon has no identification block")
        if not self._busy.acquire(blocking=False):
            raise ControlError("identify: an identification is already running; wait for its "
                               "reply")
        try:
            try:
                return self._run(who)
            except ControlError as exc:
                log.warning("identify_failed", reason=str(exc), **who)
                raise
        finally:
            self._busy.release()

    def _run(self, who: dict) -> dict:
        rpm = self._check_ready()
        t0 = time.monotonic()
        was = self._fade_out()
        try:
            gaps = self._probe()
            ident, sp = self._fit(rpm, gaps)
            path = self._store(sp)
            self._load(sp, path)
        finally:
            self._restore(was)
        result = self._result(ident, sp, path, rpm, gaps, was, round(time.monotonic() - t0, 3))
        axes = result["at_running_speed"]
        log.info("identify", path=path, points=result["points"], rpm=result["rpm"],
                 seconds=result["seconds"], seq_gaps=gaps,
                 gain_1x=axes["1x"]["gain_v_per_v"], phase_1x_deg=axes["1x"]["phase_deg"], **who)
        return result

    def _check_ready(self) -> float:
        """The running speed (rpm); ControlError unless the tach is locked at a non-zero speed
        and the daemon is running."""
        rec = self._monitor.record()
        rpm = float(rec[shm.R_RPM]) if rec is not None else 0.0
        tcode = int(rec[shm.R_TACH_STATE]) if rec is not None else 0
        tname = TACH_STATE_NAMES[tcode] if 0 <= tcode < len(TACH_STATE_NAMES) else str(tcode)
        if not (rpm > 0.0):
            raise ControlError(f"identify: the speed is zero (tach {tname}); spin the rotor up "
                               "to a steady speed first (the probe is fitted around the running "
                               "speed's harmonics)")
        if tcode != TACH_LOCKED:
            raise ControlError(f"identify: the tach is not locked (state {tname}, {rpm:.0f} "
                               "rpm); wait for a steady speed")
        state = self._monitor.daemon_state()
        if state != "running":
            raise ControlError(f"identify: the daemon is {state}; the probe needs a running "
                               "loop with samples")
        return rpm

    def _fade_out(self) -> dict:
        """Disable every axis (the balancer fades out); returns which were enabled."""
        s = self._settings
        with s.lock:
            was = dict(s.enabled)
            self.running = True
            self.phase = "fading"
            try:
                s.apply(enabled={a: False for a in AXES})
            except ControlError:
                self.running = False
                self.phase = None
                raise
        return was

    def _restore(self, was: dict) -> None:
        """The axes that were enabled are enabled again (even when the loop does not
        acknowledge it: logged)."""
        s = self._settings
        with s.lock:
            self.running = False
            self.phase = None
            try:
                s.apply(enabled=was, rollback=False)
            except ControlError as exc:
                log.error("identify_restore_failed", reason=str(exc))

    def _probe(self) -> int:
        """Wait for the fade, ask the loop for the run and wait until it is done; returns the
        board samples missing during the probe."""
        cfg, blk, hdr, life = self._loop_cfg, self.block, self.block.hdr, self._life
        seq = int(hdr[H_REQ]) + 1
        # the balancer fades out (bank fade), then the probe runs alone
        fade_s = max(ax.fade_s for ax in self._settings.axes.values())
        self._wait_loop_ticks(int(math.ceil(fade_s * cfg.fs)) + 4, "fading the balancer out")
        hdr[H_PROGRESS] = 0      # the last run's count until the loop starts this one
        hdr[H_REQ] = seq
        self.phase = "probing"
        progress, t_prog = -1, time.monotonic()
        while int(hdr[H_DONE]) != seq:
            if int(hdr[H_ABORT]) == seq:
                why = ABORT_REASONS.get(int(hdr[H_ABORT_WHY]), "unknown reason")
                raise ControlError(f"identify: aborted after {int(hdr[H_PROGRESS])} of "
                                   f"{blk.ticks} ticks: {why}; nothing was stored")
            if life.stop_evt.is_set() or life.state != "running" or life.failed:
                hdr[H_CANCEL] = seq
                raise ControlError("identify: the daemon is stopping; nothing was stored")
            p = int(hdr[H_PROGRESS])
            now = time.monotonic()
            if p != progress:
                progress, t_prog = p, now
            elif now - t_prog > 5.0:
                hdr[H_CANCEL] = seq
                raise ControlError(f"identify: the loop made no progress for 5 s (at {p} of "
                                   f"{blk.ticks} ticks); nothing was stored")
            time.sleep(0.02)
        return int(hdr[H_GAPS])

    def _fit(self, rpm: float, gaps: int):
        """The fit (numpy, here in the supervisor; the loop only recorded): (identifier, path)."""
        cfg = self._loop_cfg
        self.phase = "fitting"
        ident = build_identifier(cfg)
        ident.finish_from(self.block.data)
        prov = (f"ambd identify on the running rig ({cfg.driver.kind} driver, "
                f"{rpm:.0f} rpm, fs {cfg.fs:g} Hz, {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}): "
                f"stepped sine {ident.amplitude:g} V on each axis (rising as (f/100 Hz)^2 "
                f"above 100 Hz, at most {ident.probe_v.max():g} V), {ident.freq_hz.size} "
                f"log-spaced frequencies {ident.freq_hz[0]:.3g}-{ident.freq_hz[-1]:.4g} Hz, "
                f"balancer faded out, {gaps} board samples missing during the probe")
        try:
            sp = ident.result(prov)
        except Exception as exc:  # noqa: BLE001
            raise ControlError(f"identify: the fit failed: {type(exc).__name__}: {exc}") \
                from None
        if sp.freq_hz.size > MAX_PATH_FREQS:
            raise ControlError(f"identify: {sp.freq_hz.size} frequencies, the bank holds at "
                               f"most {MAX_PATH_FREQS}")
        return ident, sp

    def _store(self, sp: SecondaryPath) -> str:
        """Write the table to ``lms.secondary_path_file`` (atomically); returns the path."""
        path = self._loop_cfg.secondary_path_file()
        tmp = f"{path}.tmp{os.getpid()}"
        try:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            sp.save(tmp)
            os.replace(tmp, path)
        except OSError as exc:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise ControlError(f"identify: cannot store the table at {path} "
                               f"(lms.secondary_path_file): {exc.strerror or exc}") from None
        return path

    def _load(self, sp: SecondaryPath, path: str) -> None:
        """Hand the table to the bank: the loop swaps it in at a tick boundary and
        acknowledges."""
        blk, hdr = self.block, self.block.hdr
        self.phase = "loading"
        flat = sp.to_flat()
        blk.path[:flat.size] = flat
        hdr[H_PATH_LEN] = flat.size
        pseq = int(hdr[H_PATH_SEQ]) + 1
        hdr[H_PATH_SEQ] = pseq
        end = time.monotonic() + 2.0
        while int(hdr[H_PATH_ACK]) < pseq:
            if time.monotonic() > end:
                raise ControlError(f"identify: stored {path}, but the loop did not load it "
                                   "within 2 s (it loads it at the next start)")
            time.sleep(0.001)
        self.path_file = path
        self.path_mismatch = None           # identified at the loop's own rate

    def _result(self, ident, sp, path, rpm, gaps, was, seconds) -> dict:
        cfg, blk = self._loop_cfg, self.block
        f_run = rpm / 60.0
        axes = {}
        for i, a in enumerate(AXES):
            g = complex(sp.at(f_run)[i, i])
            axes[a] = {"gain_v_per_v": round(abs(g), 5),
                       "phase_deg": round(math.degrees(math.atan2(g.imag, g.real)), 2),
                       "interpolated_hz": [round(x, 3) for x in ident.interpolated.get(a, [])]}
        return {"path": path, "loaded": True, "rpm": round(rpm, 2),
                "running_hz": round(f_run, 3), "fs_hz": cfg.fs,
                "freq_hz": [round(float(f), 4) for f in sp.freq_hz],
                "points": int(sp.freq_hz.size), "probe_ticks": blk.ticks,
                "probe_s": round(blk.ticks / cfg.fs, 3), "seconds": seconds,
                "seq_gaps": gaps, "restored": [a for a in AXES if was[a]],
                "at_running_speed": axes}

    def _wait_loop_ticks(self, n: int, what: str, timeout: float = 5.0) -> None:
        """Wait until the loop has run ``n`` more ticks (wall-clock free: lockstep too)."""
        st = self._life.status_blk
        target = st.get(shm.S_TICKS) + n
        end = time.monotonic() + timeout + n / self._loop_cfg.fs
        while st.get(shm.S_TICKS) < target:
            if time.monotonic() > end:
                raise ControlError(f"identify: the loop stopped ticking while {what}")
            time.sleep(0.002)
