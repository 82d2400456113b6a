"""Calibration stages: designs run on the engine, fitted and solved for a measured target."""
