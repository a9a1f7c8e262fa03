# The daemon's service side (rtcontrol/service/config.py, docs/service.md).
socket: /run/rtcontrol/control.sock
socket_mode: "0660"          # who may connect: the daemon's user and socket_group (status + estop)
socket_group: null           # e.g. rtcontrol; null: the daemon's own group
motion_group: null           # who may also arm/start/stop/reset/disarm besides root and the daemon's user
runs_dir: /var/lib/rtcontrol/runs
max_request_bytes: 4096
