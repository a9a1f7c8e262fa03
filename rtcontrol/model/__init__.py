"""The platform model: parameters and kinematics (eq 1-9). Pure computation; imports only rtcontrol.core."""
