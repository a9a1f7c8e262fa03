# The control law's numbers (paper eq 19-22 and the fuzzy rule Table). Units in key names.

rate_hz: 1000

fuzzy:
  # filled in with the fuzzy controller (rtcontrol/fuzzy.py)
  {}
