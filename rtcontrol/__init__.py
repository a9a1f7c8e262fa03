"""rtcontrol: fuzzy impedance/force control of a 6-DOF Stewart platform."""

__version__ = "0.1.0"
