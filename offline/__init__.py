"""Offline tooling: what trains, evaluates and characterises the services, never run
live (phase training and evaluation, the emulator's characterisation)."""
