"""The control law and its parts (fuzzy, impedance, force law, servo, shaping), the supervisor, experiments. No I/O."""
