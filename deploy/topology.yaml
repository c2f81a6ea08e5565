# The stack, defined once. The native launcher (exo up) reads this file, and
# deploy/docker-compose.yml describes the same services, started the same way
# (`exo run NAME --config FILE`). Order matters: services start top to bottom,
# and imu_bridge comes last because its stream starts the run and its exit ends it.
can_bus:
  # The cross-process CAN bus when no kernel vcan exists: python-can-remote on
  # loopback, serving one python-can `virtual` channel to every client.
  server: python-can-remote
  channel: exo
  realtime: true
services:
  - name: motor_emul
    role: actuator twin behind the CAN bus (Eq. 3-5, MIT-mode firmware)
    realtime: true
  - name: torque
    role: reference torque, PID and safety; speaks MIT mode over CAN
    realtime: true
  - name: phase
    role: gait-phase estimation from IMU samples
    realtime: true
  - name: optimizer
    role: actuator design queryable (exo/optimizer/design)
  - name: imu_bridge
    role: IMU source and simulation ground truth; drives the scenario
    realtime: true
# realtime: the launcher asks the OS for SCHED_FIFO (priority realtime_priority) for
# these processes, as ros2_control does for its control loop, so the 1 kHz loops are
# not preempted by bookkeeping. Without the privilege it falls back to normal
# scheduling and says so in the log and the report.
realtime_priority: 20
# Shutdown goes upstream first so no service ever loses its input while running.
stop_order: [imu_bridge, phase, torque, motor_emul, optimizer]
