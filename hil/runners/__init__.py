"""Runners that fly the unchanged firmware against the simulated robot: lockstep, real time, serve."""
