# ambd on the embedded simulated MBC500 (hil_sim.simdriver: the hil_sim plant runs inside the loop
# process).  No hardware needed.  Reference: docs/config.md.
#   ambd --config systemd/ambd-sim.yaml
fs: 2000.0                    # Hz, the paper's sample rate
driver:
  kind: sim
  sim:
    rpm: 12000.0              # the paper's test speed (200 Hz)
    imbalance: paper          # 75 um uncontrolled runout at bearing 1
    seed: 0
    noise: true
    mode: realtime            # samples at their wall-clock instants, like the board
loop:
  clocking: driver
  priority: 80                # SCHED_FIFO; a warning and default scheduling if not permitted
  affinity: null
  mlockall: true
axes:
  default:                    # every axis starts from these ...
    enabled: false            # switch on with `ambctl enable` (or ambd --enable-at)
    algorithm: sync            # quadrature canceller; paper = eq. 11-12 FIR LMS
    reference: sine
    converge_s: 0.2           # sync: μ scheduled over speed for 20 dB in 0.2 s (0 = raw mu)
    mu: 0.01                  # raw μ: used with converge_s 0 (paper/fxlms always)
    mu_min: 0.0
    mu_max: 0.1
    taps: 20
    leakage: 0.0
    normalized: true
    harmonics: [1]
    error: displacement
    clamp_v: 1.5
    slew_v_per_s: 50000.0
    fade_s: 0.05
  1x: {}                      # ... and may override any key per axis
  1y: {}
  2x: {}
  2y: {}
safety:
  sample_timeout_s: 0.010
  tach_loss_periods: 2.0
  rpm_min: 300.0
  rpm_max: 45000.0
  error_growth_limit: 3.0
  displacement_limit_m: 0.000145
  # error: auto bounds force mode's 1x orbit here (bank orbit_limit_v by eq. 7: 0.41 V).
  # Provenance (chosen): 0.4 of the 200 um touchdown clearance (hil_sim/params.yaml touchdown);
  # the paper imbalance's force-mode orbit was 46 um at bearing 1 from 14,000 to 40,000 rpm
  # (hil_sim/force_runup.py), so 80 um leaves it 1.7x and stays 65 um inside the 145 um guard.
  # ISO 14839-2's zone B/C boundary for AMB machines is, as recalled (not checked here), also
  # 0.4 of the minimum clearance.
  orbit_limit_m: 0.00008
  weight_limit: 10000.0
  saturation_fault_s: 10.0            # s at the clamp before `saturation_timeout`; 0 = never
  auto_reset:                         # bounded automatic recovery (docs/safety.md)
    faults: [displacement_limit, error_growth]
    after_s: 1.0                      # wait: the correction has faded out
    max_resets: 3                     # per axis within window_s, then it stays latched
    window_s: 600.0
control:
  socket: null                # per-user default path, printed at start
  mode: 0o660
  group: null
telemetry:
  ring_records: 8192
  decimation: 1
  subscribe_max_hz: 100.0
  record_dir: /var/lib/ambd     # systemd StateDirectory=ambd (PrivateTmp= would hide /tmp)
sensor:                       # paper eq. 7
  lin_v_per_m: 5000.0
  cubic_v_per_m3: 24.0e+9
logging:
  format: auto
  level: info
