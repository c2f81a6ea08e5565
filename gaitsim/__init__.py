"""The gait simulation: a seeded walker (gait model, scenario timeline), the IMUs it
wears (synthesis, sensor faults) and the synthetic source built on them. Pure: no
clock, no I/O; the imu_bridge streams it live, the offline tools make datasets of it.
"""
