# Paper Fig 10: 10 N force and 15 mm position reference in z, the same 4700 N/m sponge at 9 mm.
name: fig10-sponge-10N
duration_s: 1.5
reference:
  pose: {z_mm: 15.0}
  force_N: 10.0
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 4700}
limits:
  max_force_N: 30.0
