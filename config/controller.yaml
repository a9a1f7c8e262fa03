# The control law's numbers (paper eq 19-22 and the fuzzy rule Table). Units in key names.

rate_hz: 1000

impedance:
  # eq 22: Z(s) = 1 / (M s^2 + B s + K) with M = 1 kg, xi = 0.9, wn = 500 rad/s (eq 17-18):
  # B = 900 N s/m, K = 250 000 N/m, a DC gain of 4 um/N. Discretised by exact ZOH.
  mass_kg: 1.0
  damping_ratio: 0.9
  natural_frequency_rad_per_s: 500.0

force_law:
  # eq 20: x = x_r + K_f u_fz z_out + K_int * integral(K_f u_fz z_out). Tuned once, in lockstep on the
  # simulator, against the paper's four contact scenarios together (Figs 9, 10, 18, 19); the same
  # numbers serve every object (no per-scenario tuning).
  k_f: 16.0                    # fuzzy output gain (dimensionless: z_out is already in m)
  k_int_per_s: 200.0           # integrator gain
  contact_threshold_N: 0.3     # integrator enabled above, reset below (contact lost)
  integral_limit_mm: 8.0       # clamp on K_int * integral (kind paper; scheduled: the workspace z span)
  release_speed_mm_per_s: 40.0 # contact lost: the integrator's offset ramps out at this speed (no step)
  gain_rate_limit_per_s: 1000.0 # the fuzzy gain may change by at most this per second
  force_rate_filter_hz: 400.0  # first-order low-pass on df/dt (the fuzzy controller's 2nd input)
  force_band_N: 0.5            # |f_r - f| within this counts as the FORCE phase in the record
  approach_speed_mm_per_s: 40.0 # the commanded z (reference + correction) advances into the object no faster
                               # (kind scheduled: the ceiling of its approach speed and braking bound)
  # Which law acts in contact (docs/control-law.md, "Force control over the envelope"): paper = eq 20 with
  # the keys above (k_f, k_int_per_s, integral_limit_mm: tuned on the paper's four scenarios only);
  # scheduled = a force-error integrator scaled by an online estimate of the contact stiffness, one gain
  # set for 0.5-50 N on 500-50 000 N/m. contact_threshold_N and release_speed_mm_per_s serve both.
  kind: scheduled
  scheduled:
    bandwidth_per_s: 35.0        # the force loop's first-order bandwidth once the stiffness is estimated
                                 # (45 until the robustness grid: its lead gain bandwidth x lead rang the leg
                                 # mode of a plant with 0.7x motor constants; docs/control-law.md)
    withdraw_speed_mm_per_s: 40.0 # the correction's slew limit out of the object
    lead_ms: 10.0                # force-rate lead (the plate overtravels ~10 ms after its command stops) ...
    lead_stiffness_N_per_m: 20000 # ... reached at this estimated stiffness, proportionally less below it
    lead_deadband_N_per_s: 25.0  # ... on the force rate beyond this: impacts pass (>= ~50 N/s), the 3x sensor
                                 # noise's rate (13 N/s rms) and small ringing do not
    stiffness_estimate:          # RLS on force vs penetration increments (rtcontrol/control/stiffness_estimate.py);
                                 # after two pairs a short pair of the wrong sign is noise and not taken
      initial_N_per_m: 20000     # prior until the first pairs; reset when contact is lost
      min_N_per_m: 200
      max_N_per_m: 100000
      forgetting: 0.9            # per pair
    approach:                    # v = (f_r + max(floor, fraction f_r) - threshold) / (design stiffness x reaction)
      design_stiffness_N_per_m: 50000 # the stiffest object the envelope admits (the controller is not told)
      reaction_ms: 13.0          # F/T filter + latency + the plate's stop (measured overtravel ~9-11 ms on the
                                 # nominal plant; 13 covers mass 1.3x / motor constants 0.7x, robustness grid)
      overshoot_floor_N: 0.5     # the envelope's overshoot bound max(0.5 N, 10 % f_r)
      overshoot_fraction: 0.1
      min_speed_mm_per_s: 1.0    # capped above by approach_speed_mm_per_s
    settled:                     # once the force error has held +-max(band_fraction f_r, band_floor_N) for dwell_ms
                                 # the loop integrates at this lower bandwidth, so the F/T noise moves the platform
                                 # less (3x noise: true force ripple 0.009 -> 0.004 N); beyond exit_factor x the band,
                                 # a new reference or contact lost: bandwidth_per_s again (docs/control-law.md,
                                 # "The settling gap"; absent: the full bandwidth throughout)
      bandwidth_per_s: 10.0
      band_floor_N: 0.1          # the settling band of the envelope's bound (rtcontrol/runs/metrics.py)
      band_fraction: 0.02
      dwell_ms: 50.0
      exit_factor: 2.0           # 0.2 N: ~7 sigma of the 3x sensor noise after the 100 Hz filter
    search:                      # a force asked and none felt: keep advancing (+z) at the approach speed past the
                                 # reference, until contact (docs/control-law.md, "The search move"; absent: no search)
      margin_mm: 0.5             # stop this far inside the workspace's z edge and the legs' soft stroke
      dwell_ms: 100.0            # at that limit this long with no contact: FAULT NO_CONTACT
  force_guard:                 # predicted force = f + df/dt x (latency_periods x period + drive_stop_ms)
    latency_periods: 2         # the decision reaches the drives a period later, on a period-old F/T sample
    drive_stop_ms: 8.0         # the plate's stop once commanded (simulator: 3-7 ms backing off, 8 ms 0 V braking)
    margin_N: 3.0              # the law stops pressing at the run's force limit minus this; the trip is at the limit

shaping:
  # Every move starts from the measured pose; references are rate-limited per axis and, with the two
  # acceleration keys (optional; absent: the velocity may jump), follow a trapezoidal velocity profile
  # that ends at the target with zero velocity (docs/control-law.md, free space). A bare rate limit
  # makes the servos overshoot the end of a 40 mm/s ramp by the lag they carry (11-36 um).
  max_speed_mm_per_s: 40.0     # also the approach speed onto an object
  max_rate_deg_per_s: 10.0
  max_accel_mm_per_s2: 400.0   # full speed in 0.1 s, 2 mm of braking from 40 mm/s
  max_angular_accel_deg_per_s2: 100.0

limits:
  # The safety supervisor's limits (leg length and speed come from platform.yaml legs).
  workspace:                   # pose offset from home
    x_mm: [-40.0, 40.0]
    y_mm: [-40.0, 40.0]
    z_mm: [-30.0, 30.0]
    roll_deg: [-10.0, 10.0]
    pitch_deg: [-10.0, 10.0]
    yaw_deg: [-15.0, 15.0]
  max_force_N: 60.0            # hard maximum contact force (an experiment may only lower it)
  tracking_error_mm: 3.0       # leg reference minus measured
  overruns_in_a_row: 20        # consecutive missed deadlines -> fault (libfranka's 20)
  feedback_timeout_periods: 3  # F/T samples / drive TPDOs missing this many periods -> fault
  enable_timeout_s: 2.0        # drives must reach Operation enabled this fast after arm
  stop_speed_mm_per_s: 1.0     # STOPPING ends once every leg is slower than this

timing:
  # Real-time host setup for wall-clock mode (each applied when permitted, a warning when not).
  sched_fifo_priority: 80
  cpu: 1                       # pin the control thread; null = leave the affinity alone
  lock_memory: true
  freeze_gc: true
  dma_latency: true

servo:
  # eq 21; units: e in mm, ldot in mm/s, u in V at the amplifier. K_p, K_u are the paper's PSO
  # gains (K_d below). Its K_i = 0.0255 would take ~40 s (K_u/K_i) to remove the ~1.7 um leg error that holding
  # the plate's weight costs on this platform. K_i = 10 /s does it in ~0.1 s (PI zero at 10 rad/s
  # against a ~190 rad/s position loop: ~3 deg of phase). `rtcontrol tune` retunes the four gains.
  # K_d is raised from the paper's 0.0256 to 0.05 (issue 18, robustness): the leg is a ~188 kg reflected
  # inertia damped mostly by back-EMF (Kt Kb / R (2 pi / pitch)^2 ~ 30 000 N s/m), so a plant with
  # motor constants 0.7x keeps half that damping and the eq-21 loop drops from zeta ~0.6 to ~0.38
  # (a 22 Hz resonance): the force loop around it limit-cycled +-0.08 N at ~20 Hz and the robustness
  # grid passed 11/20. K_d 0.05 gives zeta ~0.48 at 0.7x, ~0.72 nominal, ~0.98 at 1.3x: with the
  # stiffness estimate's sign rule, `rtcontrol sweep config/experiments/fig9-sponge-5N.yaml --robust`
  # 18/20, `--envelope fine --robust` 100/123, nominal `--envelope` 20/20 (docs/control-law.md,
  # "Robustness"; 0.07 loses a stiff impact at 1.3x motor constants). With force_law's second pass
  # (bandwidth 35, lead deadband, reaction 13 ms): 19/20 and 108/123.
  kp_V_per_mm: 17.993
  kd_V_s_per_mm: 0.05
  ku: 1.0128
  ki_per_s: 10.0
  # The integrator rests (keeps the load it holds) while this leg's reference moves faster than this
  # (optional; absent: it always integrates). A 40 mm/s ramp otherwise charges it with the ramp's
  # ~0.2 mm lag, and the charge took seconds to discharge after the move (issue 18's 3.5 um at 2 s).
  integrate_below_mm_per_s: 0.5
  # ... and while |e| is within this (optional, default 0): just over half an encoder count (2 mm /
  # 4096 / 2 = 0.244 um), so each leg rests at the count nearest its reference instead of hunting
  # between two counts.
  integral_deadband_um: 0.25

fuzzy:
  # Mamdani max-min, centroid (rtcontrol/control/fuzzy.py). Each set is a trapezoid [a, b, c, d] (a triangle when
  # b == c; a == b at the universe start or c == d at its end is a shoulder). Inputs outside a universe are
  # clipped to it. Neighbouring sets cross at 0.5 and every set ends at its neighbour's peak, so the
  # memberships of each input sum to 1 everywhere: no gaps, so some rule always fires.
  force_error:
    # e = f_r - f in N. +-50 N is the paper's force range; Z spans +-1 N (the paper's smallest
    # controllable range). Peaks at 0, +-1, +-5, +-20 N: fine resolution around the set-point
    # (the paper's 5-10 N experiments settle within a few N), coarse for the contact transient.
    universe: [-50, 50]
    sets:
      NL: [-50, -50, -20, -5]
      NM: [-20, -5, -5, -1]
      NS: [-5, -1, -1, 0]
      Z: [-1, 0, 0, 1]
      PS: [0, 1, 1, 5]
      PM: [1, 5, 5, 20]
      PL: [5, 20, 50, 50]
  force_rate:
    # df/dt in N/s (after the force_law.force_rate_filter_hz low-pass). The rate input only matters at
    # impacts and releases: contact at the approach speed v into stiffness K gives df/dt ~ K v
    # (4700 N/m x 40 mm/s ~ 190 N/s; 5000 N/m at 0.25 m/s ~ 1250 N/s), while the ripple of a held
    # contact (sensor noise through the 100 Hz filter, differentiated) stays inside Z. A Z set much
    # narrower than that ripple turns the Table's derivative action into a limit cycle (measured:
    # +-5 N/s sets oscillate at ~40 Hz), hence Z = +-320 N/s and peaks at 320 / 1600 / 6400 N/s.
    # Chosen with the force-law gains by lockstep sweeps over the paper's four contact scenarios.
    universe: [-12800, 12800]
    sets:
      NL: [-12800, -12800, -6400, -1600]
      NM: [-6400, -1600, -1600, -320]
      NS: [-1600, -320, -320, 0]
      Z: [-320, 0, 0, 320]
      PS: [0, 320, 320, 1600]
      PM: [320, 1600, 1600, 6400]
      PL: [1600, 6400, 12800, 12800]
  gain:
    # The impedance filter gain u_fz (scaled by force_law.k_f). 7 sets with peaks evenly spaced by
    # 0.25 and shoulders from +-0.75 to the ends (binary fractions: exact in YAML and on any grid).
    universe: [-1, 1]
    sets:
      NL: [-1, -1, -0.75, -0.5]
      NM: [-0.75, -0.5, -0.5, -0.25]
      NS: [-0.5, -0.25, -0.25, 0]
      Z: [-0.25, 0, 0, 0.25]
      PS: [0, 0.25, 0.25, 0.5]
      PM: [0.25, 0.5, 0.5, 0.75]
      PL: [0.5, 0.75, 1, 1]
  # The paper's Table: rows force error NL..PL, columns rate of force NL..PL, entries gain sets.
  rules:
    - [z, ns, nm, nl, nl, nl, nl]   # e NL
    - [z, z, ns, nm, nl, nl, nl]    # e NM
    - [z, z, z, ns, ns, nm, nl]     # e NS
    - [pl, pm, ps, z, ns, nm, nl]   # e Z
    - [pl, pm, ps, ps, z, z, z]     # e PS
    - [pl, pl, pm, pm, ps, z, z]    # e PM
    - [pl, pl, pl, pl, pm, ps, z]   # e PL
