"""Public name of the fuzzy controller (DESIGN.md): `from rtcontrol.fuzzy import FuzzyController`."""

from rtcontrol.control.fuzzy import FuzzyController, FuzzyVariable

__all__ = ["FuzzyController", "FuzzyVariable"]
