"""Subcommands of ``agro`` that need the simulated robot."""
