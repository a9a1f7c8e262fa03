# How the controller PC reaches each device. The HIL simulator serves the same addresses
# (a `virtual`/`vcan0` CAN channel, loopback UDP/HTTP, ptys), so only this file changes
# between the lab platform and a simulated run.

can:
  # filled in by the CAN drive driver (issue 4): buses, node ids, timing
  {}

ft_sensor:
  # ATI Net F/T box (drivers/netft, docs/netft.md). Lab: host 192.168.1.1 (factory default),
  # http_port 80. The simulator (hil-sim netft) serves RDT and netftapi2.xml on loopback.
  host: 127.0.0.1
  port: 49152                # RDT over UDP
  http_port: 8080            # netftapi2.xml; or give `url: http://.../netftapi2.xml`
  counts_per_force: auto     # counts per N; auto = cfgcpf from netftapi2.xml at start-up
  counts_per_torque: auto    # counts per N m; auto = cfgcpt (units converted from scfgfu/scfgtu)
  http_timeout_s: 2.0
  timeout_periods: 5         # control periods without a new record -> F/T timeout fault
  filter:
    type: butterworth2       # none | first_order | butterworth2 (run at the control rate)
    cutoff_hz: 100.0
  bias_on_start: software    # none | software (average, subtract) | hardware (command 0x0042)
  software_bias_samples: 200
  kernel_filter: true        # connect() the socket so the kernel drops other sources

estop:
  # filled in by the serial device drivers (issue 6)
  {}

haptic:
  # filled in by the serial device drivers (issue 6)
  {}
