"""Synthetic data: simulated participants and rendered overhead sessions."""
