name: fault-drill
description: Walk at 1.0 m/s through injected faults - a 200 ms thigh-IMU dropout, 100 ms of CAN silence, then driver over-temperature (FAULT).
duration_s: 14
seed: 0
gait: {speed_mps: 1.0}
events:
  - {t: 5.0, action: imu_fault, side: right, segment: thigh, fault: dropout, duration_s: 0.2}
  - {t: 8.0, action: can_fault, side: right, fault: silence, duration_s: 0.1}
  - {t: 10.0, action: can_fault, side: right, fault: over_temperature, value: 60.0, duration_s: 3.0}
