# Paper Fig 17: in contact at 10 N (reference z 15 mm, sponge at 9 mm), then the position
# reference goes back to z = 0 while the 10 N force reference stays: the platform must leave
# the object with no force spike above the reference and no fault.
name: fig17-leave-contact
duration_s: 2.5
reference:
  waypoints:
    - {t_s: 0.0, z_mm: 15.0}
    - {t_s: 1.2, z_mm: 15.0}
    - {t_s: 1.2, z_mm: 0.0}
  force_N: 10.0
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 4700}
limits:
  max_force_N: 30.0
