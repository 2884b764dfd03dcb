"""Grasp poses and the ranking of grasp candidates."""
