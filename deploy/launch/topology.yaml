# The stack, defined once. The native launcher (exo up) reads this file, and
# deploy/docker-compose.yml describes the same services, started the same way
# (`exo run NAME --config FILE`). Order matters: services start top to bottom,
# and imu_bridge comes last because its stream starts the run and its exit ends it.
can_bus:
  # The cross-process CAN bus when no kernel vcan exists: a server for python-can's
  # `remote` interface on loopback, one virtual channel shared by every client.
  # exo-relay (deploy/can_relay) speaks python-can-remote's protocol in one thread;
  # python-can-remote's own server works the same and costs several times the CPU
  # (docs/can.md, "The bus server").
  server: exo-relay
  channel: exo
  realtime: 28
# cpus: [N, ...] (per service, monitor, recorder) pins a process's threads to those
# CPUs once it is up; a host without every CPU named is not pinned at all, and
# `exo up --no-pin-cpus` ignores the layout. None is set: on this project's 2-vCPU
# machine every layout measured was worse for real time, although pinning the two
# 1 kHz loops together saved ~10 % of the stack's CPU (1.38 against 1.52 cores). This
# kernel budgets real-time time per CPU (950 ms per second): with the loops on one CPU
# and the rest free, that CPU passed the limit and the chain froze for 50-64 ms; with
# the IMU path and the observers on the other CPU, the estimator went stale for over
# 30 ms in 1-3 runs of 3 (docs/performance.md, "Measured and not adopted"). On a board
# with more cores, a layout that gives the loops a CPU of their own is the place to start.
services:
  - name: motor_emul
    role: actuator twin behind the CAN bus (Eq. 3-5, MIT-mode firmware)
    realtime: 26
  - name: torque
    role: reference torque, PID and safety; speaks MIT mode over CAN
    realtime: 24
  - name: phase
    role: gait-phase estimation from IMU samples
    realtime: 29
  - name: optimizer
    role: actuator design queryable (exo/{device}/optimizer/design)
  - name: imu_bridge
    role: IMU source and simulation ground truth; drives the scenario
    realtime: 30
# exo up --record starts the MCAP recorder (deploy/recording) before every service and
# stops it after all of them. It is an observer: normal scheduling, niced so other
# normal work does not starve it. It was real-time (23, its writer 19) while publishers
# blocked on a slow reader; with congestion control DROP a slow recorder loses only its
# own samples, counted as gaps, and as a real-time process its half a core took the
# chain past the kernel's real-time limit (950 ms per second): the whole chain froze
# for up to 50 ms at a time (worst torque-loop lateness 43-70 ms with --record, tracking
# up to 5.8 % of peak; docs/performance.md).
recorder:
  role: MCAP recorder of every Zenoh topic and CAN frame
  nice: -10
# The launcher's monitor (report and dashboard) subscribes to the chain's topics too.
# It runs at normal priority, its Zenoh I/O threads and consumer niced to -10 so other
# normal work does not starve them.
# At SCHED_FIFO 21 (the whole process), its 15 % of a CPU took the real-time load of a
# 2-vCPU host past the kernel's limit (950 ms per second), and every run froze the
# whole chain for ~50 ms at a time (worst torque-loop lateness 44-66 ms; tracking up to
# 9.8 % of peak). With only its Zenoh I/O threads real-time (`realtime: 21` here), two
# of five evaluations still passed 3 % at 1.5 m/s. See docs/torque.md, "Host setup".
monitor:
  nice: -10
# realtime: N asks the OS for SCHED_FIFO at priority N, as ros2_control does for
# its control loop, so the loops are not preempted by bookkeeping. SCHED_FIFO does
# not time-slice between equal priorities, so each stage gets its own level: the
# IMU source (the wearer's clock) highest, then the estimator, the bus, the actuator
# and the controller. The estimator ranks second because it does little work per
# sample yet sits on the latency path (its delay is the reference torque's lag), and
# because a crashed process is torn down at its own priority: ranked last, a killed
# estimator took 8-28 ms to close its sockets on a loaded host, and the controller
# learns of the death only then (docs/torque.md, "Scheduling"). Without the privilege
# the launcher falls back to normal scheduling and says so in the log and report.
# Shutdown goes upstream first so no service ever loses its input while running.
stop_order: [imu_bridge, phase, torque, motor_emul, optimizer]
