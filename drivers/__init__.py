"""Hardware drivers behind small typed interfaces (CAN drives, F/T sensor, e-stop, haptic)."""
