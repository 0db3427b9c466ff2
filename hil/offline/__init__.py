"""Offline work on a run: simulation, replay, tuning, identification, servo figures."""
