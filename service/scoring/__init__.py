"""Suction grasp quality models."""
