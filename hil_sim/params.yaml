# MBC500 plant parameters: the one home of every model parameter (hil_sim).
#
# Every leaf is {value, unit, source}.  `source` is the provenance: "paper: eq. N / section" for
# what the paper fixes, "fitted: to what" for an unknown fitted to what the paper reports, or
# "chosen: why" for a modelling choice the paper does not constrain.  docs/plant.md explains the
# fit.  hil_sim.params.load_params() validates this file (unknown keys, types, physical ranges).
# Axial coordinate z: rotor centre at 0, bearing 1 at -(L/2 - l1), bearing 2 at +(L/2 - l1).

rotor:
  mass_kg:
    value: 0.45
    unit: kg
    source: "chosen: small steel spindle; sized so the synchronous force that cancels 75 um runout at 200 Hz (m e w^2, 31.4 N) stays well inside the actuator's 87.5 N (physics-notes)"
  length_m:
    value: 0.30
    unit: m
    source: "chosen: MBC500 spindle scale (about 30 cm)"
  bearing_from_end_m:
    value: 0.10
    unit: m
    source: "chosen: l1 (paper nomenclature); bearings inboard (a = L/2 - l1 = 50 mm) so pitch can sit below bounce (physics-notes)"
  sensor_from_end_m:
    value: 0.09
    unit: m
    source: "chosen: l2; sensors just outboard of the bearings, 'nearly collocated' (paper, Sensor Dynamics)"
  inertia_kg_m2:
    value: 0.005425
    unit: kg m^2
    source: "fitted: I0 so that the closed-loop FRF 1x->1x pitch peak is at 45 Hz (paper, Controller Dynamics / Fig. 6); radius of gyration 110 mm, i.e. mass outboard of the bearings (end disks)"
  gravity_m_s2:
    value: 9.81
    unit: m/s^2
    source: "paper: gravity acts on the y axis only (Plant Dynamics)"

bending:
  freq_hz:
    value: [1150.0, 3170.0]
    unit: Hz
    source: "chosen: first two free-free modes above the rig's 40,000 rpm (667 Hz) so it never crosses a critical speed (paper, Introduction); ratio 2.757 of a uniform free-free beam"
  damping_ratio:
    value: [0.005, 0.005]
    unit: "1"
    source: "chosen: typical structural damping of a steel shaft ('experimentally derived damping', paper eq. 4; the value is not given)"

sensor:
  lin_v_per_m:
    value: 5000.0
    unit: V/m
    source: "paper: eq. 7"
  cubic_v_per_m3:
    value: 24.0e+9
    unit: V/m^3
    source: "paper: eq. 7"
  noise_v_rms:
    value: 0.002
    unit: V
    source: "chosen: eddy-current probe plus 16-bit DAQ noise, 2 mV rms per sample (0.4 um)"

controller:
  gain:
    value: 1.41
    unit: V/V
    source: "paper: eq. 8"
  zero_s:
    value: 8.9e-4
    unit: s
    source: "paper: eq. 8 numerator time constant"
  pole1_s:
    value: 3.3e-4
    unit: s
    source: "paper: eq. 8"
  pole2_s:
    value: 2.2e-5
    unit: s
    source: "paper: eq. 8 (the 7.2 kHz pole)"

actuator:
  gap_m:
    value: 4.0e-4
    unit: m
    source: "paper: eq. 10, gap at equilibrium"
  bias_a:
    value: 0.5
    unit: A
    source: "paper: eq. 10, bias current"
  k_n_m2_a2:
    value: 1.4e-5
    unit: N m^2/A^2
    source: "fitted: k = A mu0 N^2/4 (eq. 9-10) so the maximum differential force 4 k I0^2/g0^2 (87.5 N) is well above (2.8x) the synchronous force that cancels the paper's 75 um runout (31.4 N)"
  amp_gain_a_per_v:
    value: 0.2036
    unit: A/V
    source: "fitted: transconductance so the closed-loop FRF 1x->1x bounce peak is at 70 Hz (paper, Controller Dynamics / Fig. 6)"
  amp_bandwidth_hz:
    value: 500.0
    unit: Hz
    source: "fitted: first-order current-loop bandwidth (coil inductance); with amp_gain and I0 so that the FRF shows two separate, well-damped peaks at 45 and 70 Hz (paper Fig. 6) - a faster amplifier leaves the PID's full lead and merges them into one"
  current_limit_a:
    value: 0.5
    unit: A
    source: "chosen: control current limited to +-bias, so each coil current stays between 0 and 2*bias (magnets only pull)"
  input_limit_v:
    value: 10.0
    unit: V
    source: "chosen: +-10 V analog range of the BNC correction input / amplifier input stage"
  gravity_offset_fraction:
    value: 1.0
    unit: "1"
    source: "paper: 'At equilibrium, the gap is 0.0004 m' (eq. 10) - the rotor is centred under gravity, so the y amplifiers add a static offset current carrying this fraction of the weight (0: PID-only sag)"
  gap_floor_m:
    value: 1.0e-4
    unit: m
    source: "chosen: smallest magnetic gap used in eq. 10 (the force saturates there, as the iron does): reached only 0.1 mm beyond the touchdown clearance, so no input can make the magnet force run away; keeps it finite always"

touchdown:
  clearance_m:
    value: 2.0e-4
    unit: m
    source: "chosen: backup-bearing radial clearance = half the 0.4 mm gap (range of motion 0.4 mm diametral, paper Sensor Dynamics), so the rotor never reaches the pole faces"
  stiffness_n_per_m:
    value: 5.0e+7
    unit: N/m
    source: "chosen: backup-bearing contact stiffness, far above the magnets' largest negative stiffness at the clearance (3.5e6 N/m at full current), 7 um penetration under their largest pull there (350 N)"
  damping_n_s_per_m:
    value: 3000.0
    unit: N s/m
    source: "chosen: contact damping, about 0.6 of critical for the rotor's effective mass at a bearing (0.13 kg) (a dead, non-bouncing touchdown)"

tach:
  duty:
    value: 0.5
    unit: "1"
    source: "chosen: half the revolution high, so the level stays high for at least one 2 kHz sample up to 60,000 rpm"
  jitter_s_rms:
    value: 2.0e-6
    unit: s
    source: "chosen: optical once-per-rev pickup edge jitter"

imbalance:
  axial_from_bearing1_m:
    value: 0.0
    unit: m
    source: "paper: imbalance simulated at bearing 1 in X and Y (LMS Simulation)"
  paper_mass_ecc_kg_m:
    value: 1.990e-5
    unit: kg m
    source: "fitted: 75 um zero-to-peak 1x runout at sensors 1x/1y at 12,000 rpm with the PIDs closed (paper Fig. 10)"
  natural_mass_ecc_kg_m:
    value: 1.3563e-6
    unit: kg m
    source: "fitted: 5 um zero-to-peak 1x runout at 12,000 rpm (a shaft's own residual imbalance)"
  phase_rad:
    value: 0.0
    unit: rad
    source: "chosen: imbalance at rotor angle 0 (the tach edge)"

integration:
  substeps:
    value: 4
    unit: "1"
    source: "chosen: substeps per tick (8 kHz at 2 kHz). The linear part is exact (matrix exponential, the 7.2 kHz PID pole included) and the nonlinear residuals are second order (Adams-Bashforth 2), so 4 substeps stay within 0.2 % of a 128-substep reference (tests/unit/hil_sim/test_plant.py)"
  contact_microsteps:
    value: 8
    unit: "1"
    source: "chosen: a substep in which a bearing strikes or leaves the backup bearing is redone in this many micro-steps (16 us at 2 kHz), so a fast impact cannot overshoot the clearance by a whole substep's travel (tests/unit/hil_sim/test_plant.py absurd-input test)"
