# Position control in free space (paper Fig 14's precision claim: 0.5 um, 0.43 udeg): a move in
# all six axes, then a hold; the steady-state errors are taken over the last 0.5 s from the FK of
# the encoder readings.
name: free-space-precision
duration_s: 4.0
reference:
  waypoints:
    - {t_s: 0.0, x_mm: 0.0}
    - {t_s: 1.0, x_mm: 5.0, y_mm: -3.0, z_mm: 4.0, roll_deg: 1.0, pitch_deg: -1.0, yaw_deg: 2.0}
  force_N: 0.0
