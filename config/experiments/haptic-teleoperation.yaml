# Teleoperation: the pose reference comes from the haptic device (devices.yaml haptic: scale 0.1,
# dead-man button 0, workspace clamp, rate limit); the measured contact force is fed back to the
# stylus. In the simulator a scripted operator holds the dead-man from 0.8 s, moves the stylus up
# 120 mm (12 mm of platform travel: through the sponge's surface at 9 mm), sideways, then back.
name: haptic-teleoperation
duration_s: 4.0
reference:
  source: haptic
  pose: {}
  force_N: 0.0
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 4700}
  haptic:
    waypoints:                      # stylus, times from the simulator's start
      - {t_s: 0.0, z_mm: 0.0}
      - {t_s: 0.8, z_mm: 0.0, buttons: 1}
      - {t_s: 2.0, z_mm: 100.0, buttons: 1}
      - {t_s: 2.8, z_mm: 100.0, x_mm: 50.0, buttons: 1}
      - {t_s: 3.6, z_mm: 0.0, x_mm: 0.0, buttons: 1}
      - {t_s: 5.0, z_mm: 0.0, x_mm: 0.0, buttons: 1}
