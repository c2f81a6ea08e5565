# The stack, defined once. The native launcher (exo up) reads this file, and
# deploy/docker-compose.yml describes the same services, started the same way
# (`exo run NAME --config FILE`). Order matters: services start top to bottom,
# and imu_bridge comes last because its stream starts the run and its exit ends it.
can_bus:
  # The cross-process CAN bus when no kernel vcan exists: python-can-remote on
  # loopback, serving one python-can `virtual` channel to every client.
  server: python-can-remote
  channel: exo
services:
  - name: motor_emul
    role: actuator twin behind the CAN bus (Eq. 3-5, MIT-mode firmware)
  - name: torque
    role: reference torque, PID and safety; speaks MIT mode over CAN
  - name: phase
    role: gait-phase estimation from IMU samples
  - name: optimizer
    role: actuator design queryable (exo/optimizer/design)
  - name: imu_bridge
    role: IMU source and simulation ground truth; drives the scenario
# Shutdown goes upstream first so no service ever loses its input while running.
stop_order: [imu_bridge, phase, torque, motor_emul, optimizer]
