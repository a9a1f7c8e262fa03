# Free space, issue 18: pose steps commanded as steps (two waypoints at the same time), each held
# 1.5 s after the shaped reference stops: the six-axis step of free-space-six-axis-step.yaml, then
# single-axis steps to the workspace edges (controller.yaml limits.workspace) in z, x and yaw, each
# 0.1 mm / 0.1 deg inside the edge: the supervisor checks the measured pose, which the encoders know
# to ~1 um only (an edge reached exactly would trip WORKSPACE on a count's flicker).
# tests/test_free_space_settle.py asserts every step's error 1.0-1.5 s after its reference stopped.
name: free-space-edge-steps
duration_s: 10.3
reference:
  waypoints:
    - {t_s: 0.0, x_mm: 5.0, y_mm: -3.0, z_mm: 4.0, roll_deg: 1.0, pitch_deg: -1.0, yaw_deg: 1.0}
    - {t_s: 1.8, x_mm: 5.0, y_mm: -3.0, z_mm: 4.0, roll_deg: 1.0, pitch_deg: -1.0, yaw_deg: 1.0}
    - {t_s: 1.8, z_mm: -29.9}
    - {t_s: 4.4, z_mm: -29.9}
    - {t_s: 4.4, x_mm: 39.9}
    - {t_s: 7.1, x_mm: 39.9}
    - {t_s: 7.1, yaw_deg: 14.9}
  force_N: 0.0
