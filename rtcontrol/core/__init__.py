"""Base layer: errors, the config Section, small linear algebra, paths, logging. Imports nothing of the project."""
