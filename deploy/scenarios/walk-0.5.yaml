name: walk-0.5
description: Steady level walking at 0.5 m/s.
duration_s: 20
seed: 0
gait: {speed_mps: 0.5}
events: []
