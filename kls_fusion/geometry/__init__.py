"""Shared geometry below every other layer: SO(3), quaternions, Earth models, pose interpolation."""
