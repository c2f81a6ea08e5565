name: walk-2.0
description: Steady level walking at 2.0 m/s.
duration_s: 20
seed: 0
gait: {speed_mps: 2.0}
events: []
