name: walk-1.5
description: Steady level walking at 1.5 m/s.
duration_s: 20
seed: 0
gait: {speed_mps: 1.5}
events: []
