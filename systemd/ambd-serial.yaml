# ambd against a DSP board on the MBC500's BNC I/O over a serial line (drivers.serial; the wire
# protocol is in docs/protocol.md).  For the HIL bench: `amb-hil serve --transport serial
# --link /tmp/amb-bench` and set url: /tmp/amb-bench.  Reference: docs/config.md.
# USB-serial adapters buffer 16 ms by default: set their latency timer to 1 ms (docs/protocol.md).
fs: 2000.0
driver:
  kind: serial
  serial:
    url: /dev/ttyUSB0         # any pyserial URL: /dev/ttyUSB0, a pty, socket://host:port
    baudrate: 3000000
    exclusive: true
loop:
  clocking: driver            # the board streams samples at fs; each tick answers one
  priority: 80
  affinity: [1]               # keep the loop on its own CPU
  mlockall: true
axes:
  default:
    enabled: false
    algorithm: sync            # quadrature canceller; paper = eq. 11-12 FIR LMS
    reference: sine
    converge_s: 0.2           # sync: μ scheduled over speed for 20 dB in 0.2 s (0 = raw mu)
    mu: 0.01                  # raw μ: used with converge_s 0 (paper/fxlms always)
    mu_max: 0.1
    taps: 20
    clamp_v: 1.5
    slew_v_per_s: 50000.0
    fade_s: 0.05
safety:
  sample_timeout_s: 0.010
  max_seq_gaps_per_s: 100.0
  max_bad_frame_rate: 0.01
control:
  socket: /run/ambd/control.sock   # systemd RuntimeDirectory=ambd
  mode: 0o660
  group: ambd
telemetry:
  record_dir: /var/lib/ambd
sensor:
  lin_v_per_m: 5000.0
  cubic_v_per_m3: 24.0e+9
logging:
  format: auto
  level: info
