"""Estimators and control laws as clock-free objects."""
