"""The simulated MBC500: two bearings, four axes, four analog PIDs, rotation, tach, imbalance.

Physics per plane (x and y, identical; gravity on y only), see docs/plant.md:

* rigid body (paper eq. 1-3) plus the first two free-free bending modes (eq. 4-6, outputs summed);
* eddy-current sensors at X1/X2 (eq. 7); actuators at x1/x2 (eq. 10 with the sign that makes the
  bearing open-loop unstable: ``F = k (I0+i)^2/(g0-x)^2 - k (I0-i)^2/(g0+x)^2`` along +x);
* a first-order voltage-to-current amplifier with a current limit (coil currents in [0, 2 I0]);
* the four analog PIDs (eq. 8), each switchable off (then ``u`` is that axis's control voltage);
* a backup-bearing contact at the touchdown clearance (finite force always);
* rotation (constant speed or a ramp), rotor angle, a once-per-rev tach with seeded jitter;
  imbalance as a rotating force ``m e w^2`` at bearing 1 (X: cos, Y: sin of angle + phase).

Integration: per substep, the linear part (mechanics with the linearised actuator, PIDs,
amplifiers, and the backup-bearing springs while pressed) is advanced by its exact matrix
exponential (one per PID-switch x contact configuration, computed at construction); the
nonlinear residuals (eq. 10 minus its linearisation, the cubic term of eq. 7) are held at
their Adams-Bashforth-2 midpoint value (second order), the rotating imbalance at the
substep's midpoint angle; a substep in which a bearing strikes or leaves the backup bearing
is redone in micro-steps.  One ``@njit(cache=True, error_model="numpy")`` kernel per tick on one preallocated
buffer (docs/plant.md).

This module is the plant's interface: :class:`Plant` (construction, validation, set-points,
state read-outs) and the truth-row layout ``AUX_*`` that :meth:`Plant.run` fills.  The
kernels and the state layout they step live in :mod:`hil_sim.plant_kernels`.  Imports
``numpy``, ``drivers.sample``, ``hil_sim.model``, ``hil_sim.params`` and
``hil_sim.plant_kernels``.
"""

from __future__ import annotations

import math

import numpy as np

from drivers import sample as S

from .model import IN_GRAV, IN_IMB, N_STATE, discretise, plane_matrices
from .params import Params, load_params
from .plant_kernels import (AUX_ANGLE, AUX_CONTACT, AUX_CURRENT, AUX_DISP, AUX_FORCE, AUX_LEN,
                            AUX_RPM, AUX_XB, BLOB_LEN, G_CUB, G_DUTY, G_FS, G_G0, G_GFLOOR, G_GRAV,
                            G_I0, G_ILIM, G_JIT, G_K, G_KI, G_KS, G_LEN, G_LIN, G_MICRO, G_NOISE,
                            G_RB, G_RS, G_SUB, G_TD_C, G_TD_D, G_TD_K, G_ULIM, JIT_BLOCK,
                            JIT_MARGIN, M_ALPHA, M_CFG_X, M_CONTACT, M_CURR, M_DISP, M_FORCE,
                            M_IMB_PHASE, M_JIT_IDX, M_ME, M_NEXT_EDGE, M_NOISE_IDX, M_OMEGA,
                            M_OMEGA_END, M_PHI, M_SIZE, M_T, NCOL, NOISE_BLOCK, NP, N_CFG, OFF_GEO,
                            OFF_JIT, OFF_M, OFF_MAT, OFF_NOISE, OFF_X, ZW, aux_row_kernel,
                            run_kernel, step_kernel)

__all__ = ["AUX_ANGLE", "AUX_CONTACT", "AUX_CURRENT", "AUX_DISP", "AUX_FORCE", "AUX_LEN", "AUX_RPM",
           "AUX_XB", "IMBALANCE_PRESETS", "Plant"]

IMBALANCE_PRESETS = ("paper", "natural", "none")


class Plant:
    """The MBC500 model behind the sampled BNC interface (see docs/architecture.md).

    ``Plant(params=None, *, fs=2000.0, rpm=12000.0, rpm_ramp=0.0, rpm_end=None,
    imbalance="paper", seed=0, noise=True, pid_enabled=(True,)*4)``.  Construction is not
    RT-safe (builds and exponentiates the matrices, compiles the kernel on first use).
    """

    def __init__(self, params: Params | None = None, *, fs: float = 2000.0, rpm: float = 12000.0,
                 rpm_ramp: float = 0.0, rpm_end: float | None = None, imbalance: str = "paper",
                 seed: int = 0, noise: bool = True, pid_enabled=(True, True, True, True),
                 substeps: int | None = None):
        self.params = params if params is not None else load_params()
        p = self.params
        fs = float(fs)
        if not (math.isfinite(fs) and fs > 0):
            raise ValueError(f"fs: got {fs!r}; expected a sampling rate > 0 Hz")
        if imbalance not in IMBALANCE_PRESETS:
            raise ValueError(f"imbalance: got {imbalance!r}; expected one of {IMBALANCE_PRESETS}")
        pid_enabled = tuple(bool(x) for x in pid_enabled)
        if len(pid_enabled) != 4:
            raise ValueError(f"pid_enabled: got {pid_enabled!r}; expected four booleans (1x, 1y, 2x, 2y)")
        nsub = int(substeps if substeps is not None else p.integration.substeps)
        if nsub < 1:
            raise ValueError(f"substeps: got {nsub!r}; expected >= 1")
        self.fs = fs
        self.substeps = nsub
        self.noise = bool(noise)
        self.seed = seed
        h = 1.0 / (fs * nsub)

        self._blob = np.zeros(BLOB_LEN)
        b = self._blob
        mats = b[OFF_MAT:OFF_MAT + 2 * N_CFG * NCOL * NP].reshape((2 * N_CFG, NCOL, NP))
        nmic = p.integration.contact_microsteps
        rows = None
        for cfg in range(N_CFG):
            pid, cst = cfg % 4, cfg // 4
            A, B, rows_c = plane_matrices(p, (bool(pid & 1), bool(pid & 2)),
                                          contact=(cst % 3 != 0, cst // 3 != 0))
            for level, hh in ((0, h), (1, h / nmic)):
                Phi, Gam = discretise(A, B, hh)
                mats[level * N_CFG + cfg, :N_STATE, :N_STATE] = Phi.T
                mats[level * N_CFG + cfg, ZW:, :N_STATE] = Gam.T
            rows = rows_c
        self._mats = mats
        self._rows = rows
        geo = b[OFF_GEO:OFF_GEO + G_LEN]
        geo[G_RB:G_RB + 8] = rows["xb"][:, :4].ravel()
        geo[G_RS:G_RS + 8] = rows["xs"][:, :4].ravel()
        a = p.actuator
        geo[G_KS] = a.neg_stiffness_n_per_m
        geo[G_KI] = a.current_gain_n_per_a
        geo[G_K] = a.k_n_m2_a2
        geo[G_I0] = a.bias_a
        geo[G_G0] = a.gap_m
        geo[G_ILIM] = a.current_limit_a
        geo[G_ULIM] = a.input_limit_v
        geo[G_GFLOOR] = a.gap_floor_m
        geo[G_TD_C] = p.touchdown.clearance_m
        geo[G_TD_K] = p.touchdown.stiffness_n_per_m
        geo[G_TD_D] = p.touchdown.damping_n_s_per_m
        geo[G_LIN] = p.sensor.lin_v_per_m
        geo[G_CUB] = p.sensor.cubic_v_per_m3
        geo[G_NOISE] = p.sensor.noise_v_rms if self.noise else 0.0
        geo[G_DUTY] = p.tach.duty
        geo[G_JIT] = p.tach.jitter_s_rms if self.noise else 0.0
        geo[G_GRAV] = p.rotor.gravity_m_s2
        geo[G_FS] = fs
        geo[G_SUB] = nsub
        geo[G_MICRO] = nmic
        self._geo = geo

        self._x = b[OFF_X:OFF_X + 2 * NCOL].reshape((2, NCOL))
        self._m = b[OFF_M:OFF_M + M_SIZE]
        m = self._m
        m[M_NEXT_EDGE] = 2 * math.pi
        for ax, on in enumerate(pid_enabled):
            self._set_cfg_bit(ax, on)
        ss = np.random.SeedSequence(seed)
        s_noise, s_jit = ss.spawn(2)
        self._rng_noise = np.random.Generator(np.random.PCG64(s_noise))
        self._rng_jit = np.random.Generator(np.random.PCG64(s_jit))
        self._noise = b[OFF_NOISE:OFF_NOISE + NOISE_BLOCK * 4].reshape((NOISE_BLOCK, 4))
        self._jit = b[OFF_JIT:OFF_JIT + JIT_BLOCK]
        self._rng_noise.standard_normal(out=self._noise)
        self._rng_jit.standard_normal(out=self._jit)
        m[M_JIT_IDX] = 0.0
        self.set_speed(rpm, rpm_ramp, rpm_end)
        if imbalance == "paper":
            me = p.imbalance.paper_mass_ecc_kg_m
        elif imbalance == "natural":
            me = p.imbalance.natural_mass_ecc_kg_m
        else:
            me = 0.0
        self.imbalance = imbalance
        self.set_imbalance(me, p.imbalance.phase_rad)
        self._settle()
        self._sample_scratch = S.new_sample()
        self._u_scratch = S.new_command()

    # --- set-up helpers --------------------------------------------------------------------------
    def _settle(self) -> None:
        """Start on the linear part's steady state: static equilibrium under gravity plus the
        synchronous orbit of the imbalance at the initial speed (planes with both PIDs on; a
        plane with a PID off has no equilibrium and starts centred at rest)."""
        A, B, _ = plane_matrices(self.params, (True, True))
        om = float(self._m[M_OMEGA])
        me = float(self._m[M_ME])
        ph = float(self._m[M_IMB_PHASE])
        orbit = np.zeros(N_STATE, dtype=np.complex128)
        if om > 0 and me > 0:
            orbit = np.linalg.solve(1j * om * np.eye(N_STATE) - A, B[:, IN_IMB] * me * om * om * np.exp(1j * ph))
        for p in range(2):
            if int(self._m[M_CFG_X + p]) != 3:
                continue
            g = self.params.rotor.gravity_m_s2 if p == 1 else 0.0
            x_eq = np.linalg.solve(A, -B[:, IN_GRAV] * g)
            # x plane: force ~ cos(angle + phase) = Re(e^{j..}); y plane: sin = Re(-j e^{j..})
            self._x[p, :N_STATE] = x_eq + (orbit.real if p == 0 else (-1j * orbit).real)

    def _set_cfg_bit(self, axis: int, on: bool) -> None:
        plane = axis % 2
        bearing = axis // 2
        cfg = int(self._m[M_CFG_X + plane])
        cfg = (cfg | (1 << bearing)) if on else (cfg & ~(1 << bearing))
        self._m[M_CFG_X + plane] = cfg

    def _refill(self) -> None:
        m = self._m
        if int(m[M_NOISE_IDX]) >= NOISE_BLOCK:
            self._rng_noise.standard_normal(out=self._noise)
            m[M_NOISE_IDX] = 0.0
        j = int(m[M_JIT_IDX])
        if j > JIT_BLOCK - JIT_MARGIN:
            self._rng_jit.standard_normal(out=self._jit)
            m[M_JIT_IDX] = 0.0

    # --- the real-time interface ----------------------------------------------------------------
    def step(self, u: np.ndarray, sample: np.ndarray) -> None:
        """Advance one period 1/fs with ``u`` (float64[4], V) held; fill ``sample`` at t_{n+1}.

        RT-safe: one jitted call on preallocated arrays (a block refill of the seeded random
        buffers every 4096 ticks fills them in place).
        """
        if step_kernel(self._blob, u, sample):
            self._refill()

    def run(self, u_seq: np.ndarray, samples: np.ndarray, aux: np.ndarray | None = None) -> None:
        """Advance ``len(u_seq)`` ticks in one call (``u_seq[k]`` held over tick k), writing
        every sample into ``samples[k]`` and, if given, the truth row ``aux[k]`` (float64
        [n, AUX_LEN]: see ``AUX_*``: displacement, angle, rpm, force, current, contact).

        Same results as :meth:`step` in a loop (same random streams); no allocation except a
        scratch aux block when ``aux`` is None.  For offline simulation (the open-loop part of
        ``simulate.run`` and the FRF), not for the hard loop.
        """
        n = u_seq.shape[0]
        if samples.shape[0] < n or samples.shape[1] != S.SAMPLE_LEN:
            raise ValueError(f"samples: got shape {samples.shape}; expected ({n}, {S.SAMPLE_LEN})")
        if aux is None:
            aux = np.empty((n, AUX_LEN))
        elif aux.shape[0] < n or aux.shape[1] != AUX_LEN:
            raise ValueError(f"aux: got shape {aux.shape}; expected ({n}, {AUX_LEN})")
        k = 0
        while k < n:
            self._refill()
            k += run_kernel(n - k, self._blob, u_seq[k:], samples[k:], aux[k:])

    def aux_row(self, row: np.ndarray) -> None:
        """Write the truth row of the last sample (see ``AUX_*``) into ``row``. RT-safe."""
        aux_row_kernel(self._m, row)

    def warmup(self) -> None:
        """Compile the kernels (first call of each) without changing this plant's state.

        Not RT-safe (compiles or loads the numba cache, copies the state): call before ready."""
        saved = self.snapshot()
        self.step(self._u_scratch, self._sample_scratch)
        u = np.zeros((1, 4))
        self.run(u, np.zeros((1, S.SAMPLE_LEN)), np.zeros((1, AUX_LEN)))
        self.aux_row(np.zeros(AUX_LEN))
        self.restore(saved)

    def snapshot(self) -> tuple:
        """The plant's whole mutable state: a copy of its one state block (integrator state,
        speed, imbalance, noise buffers ...) and both random generators' states.  Not RT-safe
        (allocates).  ``restore(snapshot())`` later puts the plant back exactly: a run from
        there gives the same samples, bit for bit, as one from a plant built anew with the same
        arguments (``amb-hil sweep`` reuses one plant per operating point that way instead of
        rebuilding its matrices, ~0.17 s, for every case)."""
        return (self._blob.copy(), self._rng_noise.bit_generator.state, self._rng_jit.bit_generator.state)

    def restore(self, snap: tuple) -> None:
        """Put back a state taken by :meth:`snapshot` of this plant.  Not RT-safe."""
        blob, rng_noise, rng_jit = snap
        if blob.shape != self._blob.shape:
            raise ValueError(f"Plant.restore: a snapshot of {blob.shape[0]} values, expected {self._blob.shape[0]}")
        self._blob[:] = blob
        self._rng_noise.bit_generator.state = rng_noise
        self._rng_jit.bit_generator.state = rng_jit

    # --- state ----------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Time of the last sample, s. RT-safe."""
        return float(self._m[M_T])

    @property
    def rpm(self) -> float:
        """Rotor speed, rpm. RT-safe."""
        return float(self._m[M_OMEGA] * 60.0 / (2 * math.pi))

    @property
    def angle(self) -> float:
        """Rotor angle in [0, 2 pi), rad; 0 at the (jitter-free) tach edge. RT-safe."""
        return float(self._m[M_PHI] % (2 * math.pi))

    def displacement_m(self) -> np.ndarray:
        """True displacement at the four sensors (1x, 1y, 2x, 2y), m. Allocates (a copy)."""
        return self._m[M_DISP:M_DISP + 4].copy()

    def bearing_force_n(self) -> np.ndarray:
        """Actuator force (eq. 10) at the four bearing axes at the last sample, N. Allocates."""
        return self._m[M_FORCE:M_FORCE + 4].copy()

    def coil_current_a(self) -> np.ndarray:
        """Control current i (after the limit) per axis at the last sample, A. Allocates."""
        return self._m[M_CURR:M_CURR + 4].copy()

    @property
    def touched_down(self) -> bool:
        """True if a bearing was in backup-bearing contact during the last tick. RT-safe."""
        return bool(self._m[M_CONTACT])

    def state_vector(self) -> np.ndarray:
        """A copy of the 2 x 14 continuous state (see hil_sim.model). Allocates."""
        return self._x[:, :N_STATE].copy()

    @property
    def pid_enabled(self) -> tuple[bool, bool, bool, bool]:
        """The four front-panel PID switches (1x, 1y, 2x, 2y). Allocates a tuple."""
        out = []
        for ax in range(4):
            cfg = int(self._m[M_CFG_X + ax % 2])
            out.append(bool(cfg & (1 << (ax // 2))))
        return tuple(out)

    # --- set-points (RT-safe, take effect at the next tick) -----------------------------------
    def set_pid_enabled(self, axis: int | str, on: bool) -> None:
        """Switch one axis's analog PID on or off (front-panel switch). RT-safe."""
        if isinstance(axis, str):
            if axis not in S.AXES:
                raise ValueError(f"axis: got {axis!r}; expected one of {S.AXES}")
            axis = S.AXES.index(axis)
        if not (0 <= int(axis) < 4):
            raise ValueError(f"axis: got {axis!r}; expected 0..3 or one of {S.AXES}")
        self._set_cfg_bit(int(axis), bool(on))

    def set_speed(self, rpm: float | None = None, ramp: float = 0.0, end: float | None = None) -> None:
        """Set the speed (rpm; None keeps it) and an optional ramp (rpm/s) toward ``end`` rpm.

        ``ramp`` 0 holds the speed constant.  A ramp without ``end`` runs toward 0 rpm (down) or
        without limit (up).  RT-safe.
        """
        m = self._m
        if rpm is not None:
            rpm = float(rpm)
            if not (math.isfinite(rpm) and rpm >= 0):
                raise ValueError(f"rpm: got {rpm!r}; expected a speed >= 0")
            m[M_OMEGA] = rpm * 2 * math.pi / 60.0
        ramp = float(ramp)
        if not math.isfinite(ramp):
            raise ValueError(f"ramp: got {ramp!r}; expected a finite rpm/s")
        if end is None:
            end = 0.0 if ramp < 0 else 1e12
        end = float(end)
        if not (math.isfinite(end) and end >= 0):
            raise ValueError(f"end: got {end!r}; expected a speed >= 0 rpm")
        om_end = end * 2 * math.pi / 60.0
        if ramp != 0.0 and (om_end - m[M_OMEGA]) * ramp < 0:
            raise ValueError(f"end: got {end!r} rpm; a ramp of {ramp!r} rpm/s from {self.rpm:.1f} rpm never reaches it")
        m[M_ALPHA] = ramp * 2 * math.pi / 60.0 if m[M_OMEGA] != om_end else 0.0
        m[M_OMEGA_END] = om_end

    def set_imbalance(self, mass_ecc_kg_m: float, phase_rad: float = 0.0) -> None:
        """Set the imbalance (mass x eccentricity, kg m, at its axial position) and phase. RT-safe."""
        me = float(mass_ecc_kg_m)
        if not (math.isfinite(me) and me >= 0):
            raise ValueError(f"mass_ecc_kg_m: got {mass_ecc_kg_m!r}; expected a finite value >= 0")
        ph = float(phase_rad)
        if not math.isfinite(ph):
            raise ValueError(f"phase_rad: got {phase_rad!r}; expected a finite angle")
        self._m[M_ME] = me
        self._m[M_IMB_PHASE] = ph

    @property
    def mass_ecc_kg_m(self) -> float:
        """The imbalance, mass x eccentricity, kg m. RT-safe."""
        return float(self._m[M_ME])

    @property
    def imbalance_phase_rad(self) -> float:
        """The imbalance phase, rad. RT-safe."""
        return float(self._m[M_IMB_PHASE])
