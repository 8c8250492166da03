"""Hydra launcher presets (package data): slurm, ray_cluster."""
