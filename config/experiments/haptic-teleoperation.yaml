# Teleoperation: the pose reference comes from the haptic device (devices.yaml haptic: scale,
# dead-man button, workspace clamp, rate limit); the measured force is fed back to the stylus.
name: haptic-teleoperation
duration_s: 3.0
reference:
  source: haptic
  pose: {}
  force_N: 0.0
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 4700}
