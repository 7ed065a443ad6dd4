"""Calibration of the second-stage loop: bases, interaction and command matrices, references."""
