# The same topology as deploy/topology.yaml, for docker-compose.
# Every container uses the host network and binds 127.0.0.1 only: no bridge
# network, no multicast, nothing reachable from outside the machine.
x-exo-service: &exo-service
  image: exo-middleware:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  network_mode: host
  volumes:
    - ./compose/exo-peer.yaml:/config/exo.yaml:ro
  depends_on:
    - zenoh-router
    - can-bus
  restart: "no"

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    network_mode: host
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    restart: unless-stopped

  can-bus:
    # One virtual CAN channel on loopback for python-can's remote interface, served
    # by the stack's relay as topology.yaml says (`python -m can_remote` is the stock
    # server of the same protocol). On a machine with SocketCAN, drop this service
    # and set can.interface=socketcan instead.
    image: exo-middleware:latest
    network_mode: host
    entrypoint: ["python", "-m", "deploy.can_relay"]
    command: ["-i", "virtual", "-c", "exo", "-H", "127.0.0.1", "-p", "54701"]
    restart: unless-stopped

  motor_emul:
    <<: *exo-service
    command: ["run", "motor_emul", "--config", "/config/exo.yaml"]

  torque:
    <<: *exo-service
    command: ["run", "torque", "--config", "/config/exo.yaml"]
    depends_on: [zenoh-router, can-bus, motor_emul]

  phase:
    <<: *exo-service
    command: ["run", "phase", "--config", "/config/exo.yaml"]

  optimizer:
    <<: *exo-service
    command: ["run", "optimizer", "--config", "/config/exo.yaml"]

  imu_bridge:
    <<: *exo-service
    command: ["run", "imu_bridge", "--config", "/config/exo.yaml"]
    depends_on: [zenoh-router, phase, torque, motor_emul]
