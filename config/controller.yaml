# The control law's numbers (paper eq 19-22 and the fuzzy rule Table). Units in key names.

rate_hz: 1000

impedance:
  # eq 22: Z(s) = 1 / (M s^2 + B s + K) with M = 1 kg, xi = 0.9, wn = 500 rad/s (eq 17-18):
  # B = 900 N s/m, K = 250 000 N/m, a DC gain of 4 um/N. Discretised by exact ZOH.
  mass_kg: 1.0
  damping_ratio: 0.9
  natural_frequency_rad_per_s: 500.0

force_law:
  # eq 20: x = x_r + K_f u_fz z_out + K_int * integral(K_f u_fz z_out)
  k_f: 20.0                    # fuzzy output gain (dimensionless: z_out is already in m)
  k_int_per_s: 50.0            # integrator gain
  contact_threshold_N: 0.3     # integrator enabled above, reset below (contact lost)
  integral_limit_mm: 8.0       # clamp on K_int * integral (position modification)
  gain_rate_limit_per_s: 200.0 # the fuzzy gain may change by at most this per second
  force_rate_filter_hz: 60.0   # first-order low-pass on df/dt (the fuzzy controller's 2nd input)

servo:
  # eq 21 with the paper's PSO gains; units: e in mm, ldot in mm/s, u in V at the amplifier.
  kp_V_per_mm: 17.993
  kd_V_s_per_mm: 0.0256
  ku: 1.0128
  ki_per_s: 0.0255

fuzzy:
  # filled in with the fuzzy controller (rtcontrol/fuzzy.py)
  {}
