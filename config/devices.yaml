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
  # e-stop interface board (drivers/estop.py, protocol in docs/serial-protocols.md)
  port: /dev/ttyUSB0          # pyserial URL; the simulator hands out a pty path instead
  baudrate: 115200
  heartbeat_hz: 100           # the board's STATUS rate
  heartbeat_timeout_ms: 50    # no good STATUS for longer = e-stop (must exceed one period)
  crc_broken_after: 3         # consecutive CRC failures = broken stream = e-stop
  reconnect_interval_ms: 1000 # re-open attempts while the port is closed

haptic:
  # haptic bridge (drivers/haptic.py, protocol in docs/serial-protocols.md)
  port: /dev/ttyUSB1          # pyserial URL; the simulator hands out a pty path instead
  baudrate: 921600            # 1 kHz of 36-byte POSE frames needs >= 460800 on a real UART
  pose_timeout_ms: 50         # no POSE for longer = not engaged (the reference freezes)
  deadman_button: 0           # bit of the buttons mask that must be held to move the platform
  axis_map: [x, y, z]         # platform axis <- stylus axis, signed (e.g. [x, -z, y] for a Touch)
  position_scale: 0.1         # platform mm per stylus mm
  orientation_scale: 0.5      # platform deg per stylus deg
  workspace:                  # clamp of the offset from home, platform frame
    x_mm: [-20.0, 20.0]
    y_mm: [-20.0, 20.0]
    z_mm: [-15.0, 15.0]
    roll_deg: [-5.0, 5.0]
    pitch_deg: [-5.0, 5.0]
    yaw_deg: [-10.0, 10.0]
  rate_limit_mm_per_s: 20.0   # per translation axis
  rate_limit_deg_per_s: 10.0  # per rotation axis
  force_scale: 0.2            # stylus N per platform N (negative flips the direction)
  force_max_N: 3.0            # magnitude clamp of the feedback (Touch: 3.3 N peak)
