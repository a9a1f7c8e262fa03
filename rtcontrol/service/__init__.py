"""The daemon and its service process: control socket, protocol, recorder, CAN log, sd_notify, the socket client."""
