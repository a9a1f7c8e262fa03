# The platform's hardware: geometry (paper eq 1-6), leg limits, and the physical parameters the
# HIL simulator uses. The paper gives none of these numbers; they describe a plausible small lab
# hexapod built from catalogue parts (named per block). Every other file reads them from here.

geometry:
  # Joint circles and pair angles of eq 1-6. Pairs on the base are centred at 60, 180, 300 deg
  # and spread by theta_b; on the top plate the same centres with theta_t. A wide base pair
  # (100 deg) and a narrow top pair (20 deg) give the classic crossed 6-6 layout.
  r_t_m: 0.120           # top (moving) plate joint circle radius
  r_b_m: 0.200           # base plate joint circle radius
  theta_t_deg: 20.0      # angle between the two joints of a top pair
  theta_b_deg: 100.0     # angle between the two joints of a base pair
  home_height_m: 0.310   # z of the top joint plane above the base joint plane at home (legs mid-stroke)
  tool_point_m: [0.0, 0.0, 0.060]  # contact point in the top-plate frame (sensor 33 mm + probe)

legs:
  # Ball-screw actuator, joint centre to joint centre.
  length_min_m: 0.290    # fully retracted (mechanical end stop)
  length_max_m: 0.390    # fully extended (mechanical end stop): 100 mm stroke
  soft_margin_m: 0.003   # supervisor limit sits this far inside the end stops
  velocity_max_m_per_s: 0.200

moving_mass:
  # 15 mm aluminium top plate (diameter 280 mm, 2.5 kg) + ATI Gamma (0.255 kg) + probe and flange.
  mass_kg: 3.5
  inertia_kg_m2: [0.015, 0.015, 0.028]   # about the plate centre, principal axes = plate axes
  com_m: [0.0, 0.0, 0.010]                # centre of mass in the top-plate frame
  gravity_m_per_s2: 9.81

actuator:
  # Maxon RE 40 (148866, 24 V, graphite brushes) coupled directly to a 2 mm pitch ball screw,
  # Maxon encoder MR type ML 1024 CPT (4096 quadrature counts/rev), ESCON-class amplifier.
  motor:
    R_ohm: 0.299           # terminal resistance
    L_H: 8.23e-5           # terminal inductance
    Kt_Nm_per_A: 0.0302    # torque constant
    Kb_V_s_per_rad: 0.0302 # back-EMF constant (speed constant 317 rpm/V); equals Kt in SI
    J_kg_m2: 1.9e-5        # rotor 14.2 g cm^2 + screw and coupling
    B_Nm_s_per_rad: 2.0e-5 # viscous friction of motor, bearings and nut
  ball_screw_pitch_m: 0.002
  screw_efficiency: 0.9     # used by the simulator's friction model, not by the controller
  encoder_counts_per_rev: 4096
  supply_V: 24.0            # amplifier output saturates here
  current_limit_A: 10.0     # amplifier peak current limit
  leg_moving_mass_kg: 0.25  # screw shaft, rod and half the universal joint, moving along the leg

ft_sensor:
  # ATI Gamma SI-130-10 on a Net F/T box, mounted on the top plate; its frame relative to the
  # top-plate frame (translation, then roll-pitch-yaw as for poses).
  mount_offset_m: [0.0, 0.0, 0.015]
  mount_rpy_deg: [0.0, 0.0, 0.0]
  range_N: [130.0, 130.0, 400.0]
  range_Nm: [10.0, 10.0, 10.0]
  tool_mass_kg: 0.12        # what hangs below the sensor's measuring face (probe + flange)
  tool_com_m: [0.0, 0.0, 0.030]  # in the sensor frame

simulation:
  # HIL plant only (hil_sim.plant; the controller never reads this). docs/plant.md explains them.
  physics_rate_hz: 5000          # semi-implicit Euler sub-step rate (5 sub-steps per 1 ms period)
  mass_matrix_refresh_hz: 1000   # Jacobian / mass matrix / Coriolis terms re-evaluated at this rate
  end_stop_stiffness_N_per_m: 1.0e+7  # leg end stops: one-sided spring-damper on leg length
  end_stop_damping_N_s_per_m: 4.0e+4  # ~0.45 critical damping against the 188 kg reflected leg mass
  friction_smoothing_rad_per_s: 2.0   # motor speed over which the screw's Coulomb loss builds up
  # Spring-applied holding brakes (e.g. Maxon AB 28 on the RE 40): a disabled amplifier engages the
  # leg's brake where the leg is, so a disarmed platform does not back-drive onto its end stops.
  # Modelled as a stiff spring-damper at the engage point (6 N of load deflects it by 60 nm).
  brake_stiffness_N_per_m: 1.0e+8
  brake_damping_N_s_per_m: 1.4e+5
  ft_sensor:                     # the simulated sensor's own imperfections (hil_sim.sensors.FtSampler)
    rate_hz: 7000                # Net F/T internal sample rate
    noise_std_N: 0.02            # Gamma SI-130-10 resolution is 1/40 N
    noise_std_Nm: 0.0005
    bias_N: [0.0, 0.0, 0.0]
    bias_Nm: [0.0, 0.0, 0.0]
    seed: 1
