name: can-faults
description: Walk at 1.0 m/s; at t = 6 s the right actuator's replies stop for 1 s and the left driver overheats - both legs must FAULT with no further torque (run with torque.sides=[left,right]).
duration_s: 12
seed: 0
gait: {speed_mps: 1.0}
events:
  - {t: 6.0, action: can_fault, side: right, fault: silence, duration_s: 1.0}
  - {t: 6.0, action: can_fault, side: left, fault: over_temperature, value: 200.0, duration_s: 4.0}
