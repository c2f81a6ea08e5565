"""Gait datasets and the calibration of the simulated walker against real data (``exo gait``)."""
