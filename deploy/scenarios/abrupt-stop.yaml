name: abrupt-stop
description: Walk at 1.0 m/s, stop abruptly within one step at t = 8 s, stand 2 s, walk again.
duration_s: 20
seed: 0
gait: {speed_mps: 1.0}
events:
  - {t: 8.0, action: stop, duration_s: 2.0}
