"""Preference transfer: learn weights on the canonical task, predict the actual task."""
