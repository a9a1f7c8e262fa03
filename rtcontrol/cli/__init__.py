"""The command line (`rtcontrol ...`). Imported by nothing; each command imports only what it needs."""
