name: cp-crouch
description: CP-like crouch gait at 0.6 m/s - more knee flexion, reduced ROM, irregular strides, extra thigh-velocity waves.
duration_s: 20
seed: 0
gait: {speed_mps: 0.6, height_m: 1.30, mass_kg: 28.0, pattern: crouch}
events: []
