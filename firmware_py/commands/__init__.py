"""Subcommands of ``agro`` that run without the simulator."""
