# Paper Fig 19: 8 N force and 15 mm position reference in z against a 5000 N/m spring, placed
# at 13 mm here (the paper does not say; pure position control would press 10 N).
name: fig19-spring-5000
duration_s: 2.0
reference:
  pose: {z_mm: 15.0}
  force_N: 8.0
environment:
  object: {z_mm: 13.0, stiffness_N_per_m: 5000}
limits:
  max_force_N: 30.0
