"""Throws by the thousand: batch Monte Carlo, agro campaign (lockstep), the physics oracle."""
