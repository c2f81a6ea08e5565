"""Characterising the emulated actuator (bandwidth, backdrive) as the paper measured it."""
