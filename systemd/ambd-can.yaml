# ambd against a CAN DAQ on the MBC500's BNC I/O (drivers.can over python-can; IDs and packing
# in drivers/ambalance.dbc and docs/protocol.md).  The keys under `driver.can` are the can
# driver's: besides its own (can_id_base, watchdog_ms, bus_config) every key goes to can.Bus()
# unchanged, in python-can's own terms.  For the HIL bench without hardware:
#   amb-hil serve --transport can --can-interface udp_multicast --can-channel 239.74.163.2
# with interface: udp_multicast, channel: 239.74.163.2 below.  Reference: docs/config.md.
fs: 2000.0
driver:
  kind: can
  can:
    interface: socketcan
    channel: can0
    # bitrate: 1000000        # where the interface takes one (pcan, kvaser, vector, ...)
loop:
  clocking: driver
  priority: 80
  affinity: [1]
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
  socket: /run/ambd/control.sock
  mode: 0o660
  group: ambd
telemetry:
  record_dir: /var/lib/ambd
logging:
  format: auto
