# `rtcontrol tune` and `rtcontrol sweep` (rtcontrol/lab/tuning/, docs/tuning.md). Units in key names.

pso:
  swarm: 10                    # the paper's swarm size
  iterations: 10               # swarm evaluations, the initial one included
  inertia: 0.7298              # Clerc-Kennedy constriction: w = 0.7298, c1 = c2 = 1.49618
  cognitive: 1.49618
  social: 1.49618
  max_velocity_fraction: 0.2   # |v| per step <= this fraction of each gain's range
  significant_digits: 5        # candidates are rounded to this before they run: the YAML holds exactly what ran

# Search ranges, [low, high], as dotted controller.yaml keys. The paper's set (17.993 V/mm,
# 0.0256 V s/mm, 1.0128, 0.0255 1/s) lies inside; K_u and K_p multiply, so the range of K_u is narrow.
servo_gains:
  servo.kp_V_per_mm: [1.0, 60.0]
  servo.kd_V_s_per_mm: [0.0, 0.2]
  servo.ku: [0.5, 2.0]
  servo.ki_per_s: [0.0, 20.0]

# With `tune --force-gains` (eq 20: x = x_r + K_f u_fz z_out + K_int integral(K_f u_fz z_out)).
force_gains:
  force_law.k_f: [2.0, 40.0]
  force_law.k_int_per_s: [20.0, 600.0]

# Free-space scenarios for the leg servo (the paper's step and trajectory inputs). Each is an
# experiment mapping (rtcontrol/control/experiment.py schema); `shaping` replaces controller.yaml's for
# that scenario only (the step is a true step: no rate limit).
scenarios:
  - name: step-z-1mm
    shaping: {max_speed_mm_per_s: 100000.0, max_rate_deg_per_s: 100000.0}
    experiment:
      duration_s: 0.5
      reference:
        pose: {z_mm: 1.0}
  - name: trajectory
    experiment:
      duration_s: 1.5
      reference:
        waypoints:
          - {t_s: 0.0}
          - {t_s: 0.5, x_mm: 6.0, y_mm: -4.0, z_mm: 5.0, roll_deg: 1.5}
          - {t_s: 1.0, x_mm: -4.0, y_mm: 5.0, z_mm: -3.0, pitch_deg: -1.5, yaw_deg: 2.0}
          - {t_s: 1.5}

# Contact scenarios scored when force gains are tuned: overshoot, settling and steady-state
# error over their bounds, times weight_um (so 1 um of leg RMS trades against 1/weight_um of a
# bound). Files relative to this one.
force:
  weight_um: 10.0
  scenarios:
    - experiments/fig9-sponge-5N.yaml
    - experiments/fig18-spring-2300.yaml

penalty_um: 10000.0            # added to a scenario that faults or does not finish (graded by how much ran)

# The Fig 9 acceptance bounds (the control-loop issue): the sweep flags cells outside them.
bounds:
  overshoot_N: 0.5
  settling_time_fig9_s: 0.1    # the Fig 9 case itself (4700 N/m sponge, 5 N)
  settling_time_s: 0.3         # other objects and forces
  steady_state_error_N: 0.05
