"""See, record, replay: MCAP recording of every topic and CAN frame, recovery, replay,
tracing, conversion and the rerun dashboard (docs/recording.md)."""
