# Paper Fig 9: 5 N force and 11 mm position reference in z, a 4700 N/m sponge at 9 mm.
name: fig9-sponge-5N
duration_s: 2.0
reference:
  pose: {z_mm: 11.0}
  force_N: 5.0
environment:
  object: {z_mm: 9.0, stiffness_N_per_m: 4700}
limits:
  max_force_N: 30.0
