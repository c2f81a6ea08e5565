name: phase-kill
description: Walk at 1.0 m/s and kill the phase service at t = 6 s; torque must drop to zero.
duration_s: 10
seed: 0
gait: {speed_mps: 1.0}
events:
  - {t: 6.0, action: kill, service: phase}
