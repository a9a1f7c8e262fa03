# The daemon's service side (rtcontrol/service/config.py, docs/service.md).
socket: /run/rtcontrol/control.sock
socket_mode: "0660"          # who may connect: the daemon's user and socket_group (status + estop)
socket_group: null           # e.g. rtcontrol; null: the daemon's own group
motion_group: null           # who may also arm/start/stop/reset/disarm besides root and the daemon's user
runs_dir: /var/lib/rtcontrol/runs
max_request_bytes: 4096
# The control socket against floods and slow or hostile clients (docs/service.md): an `estop` line
# always gets through; over a limit a connection is served that one line and nothing else.
max_connections: 256           # in total
max_connections_per_user: 16   # per peer uid
idle_timeout_s: 60.0           # nothing asked, nothing pending: closed
max_reply_backlog_bytes: 262144  # a reader leaving more unread is dropped
max_experiment_bytes: 1048576  # `start` refuses a larger experiment file
