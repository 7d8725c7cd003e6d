"""Perception sources: observed object poses for the twin to re-register from (services/perception/README.md)."""
