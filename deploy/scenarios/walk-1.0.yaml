name: walk-1.0
description: Steady level walking at 1.0 m/s.
duration_s: 20
seed: 0
gait: {speed_mps: 1.0}
events: []
