# Paper Fig 18: 5 N force and 9 mm position reference in z against a 2300 N/m spring. The paper
# does not give the spring's position; it sits at 6 mm here, so the reference lies beyond it
# (as in Figs 9-10: pure position control would press 6.9 N).
name: fig18-spring-2300
duration_s: 2.0
reference:
  pose: {z_mm: 9.0}
  force_N: 5.0
environment:
  object: {z_mm: 6.0, stiffness_N_per_m: 2300}
limits:
  max_force_N: 30.0
