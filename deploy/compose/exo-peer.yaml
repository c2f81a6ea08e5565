# Config every service container loads in the docker-compose bring-up.
# Services are Zenoh peers that reach each other through the router on loopback;
# multicast scouting is off (the only value the schema allows).
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
  listen: []
  multicast_scouting: false
can:
  interface: remote
  channel: ws://127.0.0.1:54701/
imu_bridge:
  scenario: walk-1.0
  wait_for: [phase, torque, motor_emul]
