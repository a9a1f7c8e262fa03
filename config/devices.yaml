# How the controller PC reaches each device. The HIL simulator serves the same addresses
# (a `virtual`/`vcan0` CAN channel, loopback UDP/HTTP, ptys), so only this file changes
# between the lab platform and a simulated run.

can:
  # filled in by the CAN drive driver (issue 4): buses, node ids, timing
  {}

ft_sensor:
  # filled in by the Net F/T driver (issue 5)
  {}

estop:
  # filled in by the serial device drivers (issue 6)
  {}

haptic:
  # filled in by the serial device drivers (issue 6)
  {}
