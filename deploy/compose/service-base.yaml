# What every service container's config shares in the docker-compose bring-up.
# `exo compose secrets` adds each service's identity, password and CAN bus secret and
# writes the result to deploy/compose/secrets/config-<service>.yaml, the file that
# service's container mounts. The services are clients of the router: it
# authenticates each of them and applies the access rules (exolink/access.py,
# router_acl). Multicast scouting is off (the only value the schema allows).
zenoh:
  mode: client
  connect: ["tls/127.0.0.1:7447"]
  listen: []
  multicast_scouting: false
  tls_root_ca: /secrets/tls/ca.pem
can:
  interface: remote
  channel: ws://127.0.0.1:54701/
imu_bridge:
  scenario: walk-1.0
  wait_for: [phase, torque, motor_emul]
