"""The HIL simulator: plant dynamics, contact, device emulators on the real wire protocols."""
