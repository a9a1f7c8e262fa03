# Free space, issue 18: a step in all six axes at once (a few mm and about a degree), commanded as a
# step at t = 0 (the shaping turns it into an acceleration-limited move that ends at ~0.22 s). The
# summary's steady-state window, the last 0.5 s, is 1.3-1.8 s after the reference stops: position
# <= 0.5 um and orientation at the encoder floor (rtcontrol.control.precision, ~310 udeg here).
name: free-space-six-axis-step
duration_s: 2.0
reference:
  pose: {x_mm: 5.0, y_mm: -3.0, z_mm: 4.0, roll_deg: 1.0, pitch_deg: -1.0, yaw_deg: 1.0}
  force_N: 0.0
