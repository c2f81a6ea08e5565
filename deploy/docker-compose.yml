# The same topology as deploy/launch/topology.yaml, for docker-compose.
# Every container uses the host network and binds 127.0.0.1 only: no bridge
# network, no multicast, nothing reachable from outside the machine.
#
# First make the deployment's secrets (identities, TLS certificates, the CAN bus
# secret; docs/safety.md, "The compose bring-up"):
#     exo compose secrets
#     EXO_UID=$(id -u) EXO_GID=$(id -g) docker compose -f deploy/docker-compose.yml up
# The secrets are files of the user who made them (mode 0600), so the containers
# that read them run as that user.
x-exo-service: &exo-service
  image: exo-middleware:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  network_mode: host
  user: "${EXO_UID:-10001}:${EXO_GID:-10001}"
  depends_on:
    - zenoh-router
    - can-bus
  restart: "no"

services:
  zenoh-router:
    # A TLS listener, usrpwd for every client, deny-by-default access rules.
    image: eclipse/zenoh:1.10.2
    network_mode: host
    user: "${EXO_UID:-10001}:${EXO_GID:-10001}"
    command: ["-c", "/secrets/router.json5"]
    volumes:
      - ./compose/secrets/router.json5:/secrets/router.json5:ro
      - ./compose/secrets/zenoh-credentials.txt:/secrets/zenoh-credentials.txt:ro
      - ./compose/secrets/tls/router.pem:/secrets/tls/router.pem:ro
      - ./compose/secrets/tls/router-key.pem:/secrets/tls/router-key.pem:ro
    restart: unless-stopped

  can-bus:
    # One virtual CAN channel on loopback for python-can's remote interface, served
    # by the stack's relay as topology.yaml says (`python -m can_remote` is the stock
    # server of the same protocol). Clients must give the bus secret (can.env). On a
    # machine with SocketCAN, drop this service and set can.interface=socketcan instead.
    image: exo-middleware:latest
    network_mode: host
    entrypoint: ["python", "-m", "deploy.can_relay"]
    command: ["-i", "virtual", "-c", "exo", "-H", "127.0.0.1", "-p", "54701"]
    env_file: ./compose/secrets/can.env
    restart: unless-stopped

  motor_emul:
    <<: *exo-service
    command: ["run", "motor_emul", "--config", "/config/exo.yaml"]
    volumes:
      - ./compose/secrets/config-motor_emul.yaml:/config/exo.yaml:ro
      - ./compose/secrets/tls/ca.pem:/secrets/tls/ca.pem:ro

  torque:
    <<: *exo-service
    command: ["run", "torque", "--config", "/config/exo.yaml"]
    depends_on: [zenoh-router, can-bus, motor_emul]
    volumes:
      - ./compose/secrets/config-torque.yaml:/config/exo.yaml:ro
      - ./compose/secrets/tls/ca.pem:/secrets/tls/ca.pem:ro

  phase:
    <<: *exo-service
    command: ["run", "phase", "--config", "/config/exo.yaml"]
    volumes:
      - ./compose/secrets/config-phase.yaml:/config/exo.yaml:ro
      - ./compose/secrets/tls/ca.pem:/secrets/tls/ca.pem:ro

  optimizer:
    <<: *exo-service
    command: ["run", "optimizer", "--config", "/config/exo.yaml"]
    volumes:
      - ./compose/secrets/config-optimizer.yaml:/config/exo.yaml:ro
      - ./compose/secrets/tls/ca.pem:/secrets/tls/ca.pem:ro

  imu_bridge:
    <<: *exo-service
    command: ["run", "imu_bridge", "--config", "/config/exo.yaml"]
    depends_on: [zenoh-router, phase, torque, motor_emul]
    volumes:
      - ./compose/secrets/config-imu_bridge.yaml:/config/exo.yaml:ro
      - ./compose/secrets/tls/ca.pem:/secrets/tls/ca.pem:ro
