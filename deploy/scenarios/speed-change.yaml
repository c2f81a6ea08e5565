name: speed-change
description: Walk at 0.8 m/s, speed up to 1.5 m/s at t = 7 s, slow to 0.6 m/s at t = 14 s.
duration_s: 20
seed: 0
gait: {speed_mps: 0.8}
events:
  - {t: 7.0, action: speed, value: 1.5}
  - {t: 14.0, action: speed, value: 0.6}
