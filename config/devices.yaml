# How the controller PC reaches each device. The HIL simulator serves the same addresses
# (a `virtual`/`vcan0` CAN channel, loopback UDP/HTTP, ptys), so only this file changes
# between the lab platform and a simulated run.

can:
  # Leg drives (CiA 402, voltage mode; docs/can.md). 1 Mbit/s classic CAN, 11-bit IDs. At 1 kHz one
  # drive pair per bus: worst-case load 53 % per bus (3 drives on one bus would be 77 %, over the 70 %
  # check-config allows). Channels are the simulator's vcan; on the lab PC use can0/can1/can2.
  bitrate: 1000000
  controller_node_id: 127          # SYNC producer; heartbeat 0x77F
  controller_heartbeat_ms: 10      # produced from inside the cycle, timed by the clock (late cycles do not stretch it)
  # drives' 0x1016: no controller heartbeat this long -> fault, amplifier off. Sized for issue 9 (daemon
  # SIGKILL -> all drives off <= 100 ms): the consumer counts from the last heartbeat, 0..10 ms (+ a cycle)
  # before the death, so kill -> off = 70..80 ms + the drive's reaction (a real drive checks every ~1 ms;
  # the emulated one measured <= 5 ms, <= 18 ms on a heavily loaded host), <= 100 ms from any instant of death
  # (the drill checks consumer + 10 ms reaction <= 100). 8 heartbeat periods (CiA 301 practice >= ~3x,
  # enforced): a controller stall up to ~80 - 10 = 70 ms faults nothing (at 20 ms heartbeats, 60 ms). On
  # the shared test host a SCHED_OTHER daemon showed heartbeat gaps up to 78 ms, at SCHED_FIFO <= 30 ms.
  drive_consumer_timeout_ms: 80
  drive_heartbeat_ms: 10           # drives' 0x1017 producer time
  drive_heartbeat_timeout_ms: 50   # the driver reports a drive lost after this
  # collect() waits for TPDOs at most this fraction of the period. The cycle's budget on the bus at 1 kHz
  # (docs/timing.md): SYNC + 2 TPDOs 325 us on the wire (+ the SYNC sends, the hosts' latency); the deadline
  # 650 us; the work after the TPDOs ~100 us; 2 RPDOs 190 us on the wire: they end by 940 us, 60 us before
  # the next SYNC for a late wake-up. check-config refuses a fraction outside [wire, period - work - RPDOs].
  tpdo_deadline_fraction: 0.65
  tpdo_wait: block                 # block: sleep in select() until the first TPDO, then poll for the rest;
                                   # spin: poll throughout (an isolated core of a real-time kernel)
  tpdo_missing_limit: 3            # consecutive missing TPDOs before the supervisor is told
  quick_stop_option: 2             # 0x605A: stop, then Switch on disabled
  max_bus_load: 0.70
  eds: leg_drive.eds               # relative to this file
  buses:
    can0: {interface: socketcan, channel: vcan0}
    can1: {interface: socketcan, channel: vcan1}
    can2: {interface: socketcan, channel: vcan2}
  drives:                          # leg numbers as in the paper (1..6)
    - {leg: 1, bus: can0, node_id: 1}
    - {leg: 2, bus: can0, node_id: 2}
    - {leg: 3, bus: can1, node_id: 3}
    - {leg: 4, bus: can1, node_id: 4}
    - {leg: 5, bus: can2, node_id: 5}
    - {leg: 6, bus: can2, node_id: 6}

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
