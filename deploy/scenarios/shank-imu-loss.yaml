name: shank-imu-loss
description: Walk at 1.0 m/s; at t = 7 s the right shank IMU goes dead for 5 s, then returns - the right leg must keep its phase on the thigh IMU alone and stay in ASSIST, then switch back.
duration_s: 20
seed: 0
gait: {speed_mps: 1.0}
events:
  - {t: 7.0, action: imu_fault, side: right, segment: shank, fault: dropout, duration_s: 5.0}
