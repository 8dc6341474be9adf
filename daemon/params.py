"""The parameters the hard loop runs with, and their publishing.

Owns: the running configuration (``cfg``; a SIGHUP reload replaces it whole), each axis's live
settings (``axes``: the config's :class:`AxisConfig` with the ``set`` changes), which axes are
enabled, the per-axis reset counters, the one lock that serialises every change, and the
shared-memory parameter block (``shm.ParamBlock``).  A change is built into the whole bank
settings block (:func:`settings_block`), published through the seqlock and — by default —
acknowledged only once the loop has run a tick with it; a change the loop does not take is
rolled back and raised as ``ControlError``.

May import: daemon.shm, daemon.config, daemon.errors, daemon.loop (the parameter layout),
drivers.sample (``N_AXES``), lms_core.bank (the settings block's layout and validator).  Nothing else of the supervisor.
"""

from __future__ import annotations

import threading

import numpy as np
import structlog

from daemon import shm
from daemon.config import AXES, AxisConfig, Config
from daemon.errors import ConfigError, ControlError
from daemon.loop import param_layout
from drivers.sample import N_AXES
from lms_core import bank as B

log = structlog.get_logger("ambd")


def settings_block(cfg: Config, axes_cfg: dict[str, AxisConfig], enabled: dict[str, bool]):
    """The bank settings block [4, N_SETTINGS] for these axis configs (allocates)."""
    s = np.empty((N_AXES, B.N_SETTINGS))
    s[:] = B.DEFAULT_SETTINGS
    for i, a in enumerate(AXES):
        ax = axes_cfg[a]
        s[i, B.SET_ENABLE] = 1.0 if enabled[a] else 0.0
        s[i, B.SET_ALGORITHM] = B.ALGORITHM_NAMES.index(ax.algorithm)
        s[i, B.SET_MU] = ax.mu
        s[i, B.SET_CONVERGE_S] = ax.converge_s
        s[i, B.SET_LEAK] = ax.leakage
        s[i, B.SET_NORMALISE] = 1.0 if ax.normalized else 0.0
        s[i, B.SET_CLAMP_V] = ax.clamp_v
        s[i, B.SET_SLEW_V_PER_S] = ax.slew_v_per_s
        s[i, B.SET_REFERENCE] = B.REFERENCE_NAMES.index(ax.reference)
        s[i, B.SET_HARMONICS] = float(sum(1 << (h - 1) for h in ax.harmonics))
        s[i, B.SET_ERROR] = B.ERROR_NAMES.index(ax.error)
        s[i, B.SET_FADE_S] = ax.fade_s
        s[i, B.SET_GROWTH_LIMIT] = cfg.safety.error_growth_limit
        s[i, B.SET_WEIGHT_LIMIT] = cfg.safety.weight_limit
        s[i, B.SET_SAT_FAULT_S] = cfg.safety.saturation_fault_s
        x = cfg.safety.displacement_limit_m      # eq. 7: V = lin·X + cubic·X³
        s[i, B.SET_DISP_LIMIT_V] = cfg.sensor.lin_v_per_m * x + cfg.sensor.cubic_v_per_m3 * x ** 3
        x = cfg.safety.orbit_limit_m
        s[i, B.SET_ORBIT_LIMIT_V] = cfg.sensor.lin_v_per_m * x + cfg.sensor.cubic_v_per_m3 * x ** 3
    problems = B.validate_settings(s)
    if problems:  # the config validator should make this impossible
        raise ConfigError("settings rejected by the bank: " + "; ".join(problems))
    return s


def peer_fields(peer) -> dict:
    """The log fields naming who asked for a change (``SO_PEERCRED``)."""
    peer = peer or {}
    return {"peer_uid": peer.get("uid"), "peer_pid": peer.get("pid")}


class Settings:
    """The parameter state (see the module).  Every change goes through :meth:`apply` or
    :meth:`reset`, under :attr:`lock` (an RLock: a caller may hold it around its checks)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.lock = threading.RLock()           # serialises changes
        self.axes = {a: cfg.axes[a] for a in AXES}
        self.enabled = {a: cfg.axes[a].enabled for a in AXES}
        self.reset_counts = np.zeros(N_AXES)
        self._roff, self.plen = param_layout(B.N_SETTINGS)
        self.block: shm.ParamBlock | None = None

    def open(self) -> dict:
        """Start-up: create the parameter block and write the first one into it (the loop
        takes it when it starts).  Returns the names the loop needs."""
        self.block = shm.ParamBlock(self.plen)
        self.publish(wait=False)
        return {"params": self.block.name, "params_len": self.plen}

    def close(self) -> None:
        """Free the parameter block (after the loop stopped)."""
        if self.block is not None:
            self.block.close()
            self.block.unlink()
            self.block = None

    def publish(self, wait: bool = True, timeout: float = 1.0) -> None:
        """Build and publish the whole parameter block; with ``wait``, return only once the loop
        runs with it.  Caller holds :attr:`lock` (or is the start-up)."""
        s = settings_block(self.cfg, self.axes, self.enabled)
        vec = np.zeros(self.plen)
        vec[:self._roff] = s.ravel()
        vec[self._roff:self._roff + N_AXES] = self.reset_counts
        try:
            self.block.publish(vec, wait_ack=wait, timeout=timeout)
        except TimeoutError as exc:
            raise ControlError(f"the loop did not take the change: {exc}") from None

    def apply(self, *, axes: dict | None = None, enabled: dict | None = None,
              cfg: Config | None = None, timeout: float = 1.0, rollback: bool = True) -> None:
        """Replace what is given and publish it.  When the loop does not take it
        (ControlError), the previous values are back — unless ``rollback`` is False (a fade
        that is to stand whether or not the loop acknowledged it)."""
        with self.lock:
            prev = (self.axes, self.enabled, self.cfg)
            if axes is not None:
                self.axes = dict(axes)
            if enabled is not None:
                self.enabled = dict(enabled)
            if cfg is not None:
                self.cfg = cfg
            try:
                self.publish(timeout=timeout)
            except ControlError:
                if rollback:
                    self.axes, self.enabled, self.cfg = prev
                raise

    def reset(self, axes: list[str], peer: dict | None) -> None:
        """Count a reset for each of ``axes`` (the bank clears an axis whose counter moved) and
        publish it; logged with who asked."""
        with self.lock:
            for a in axes:
                self.reset_counts[AXES.index(a)] += 1
            self.publish()
        log.info("reset", axes=axes, **peer_fields(peer))
