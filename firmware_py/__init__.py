"""AGRO flight-phase attitude firmware.

The firmware proper: model, control laws, allocation, the 1 kHz loop, the safety
state machine and the ``agro`` command line. It never imports :mod:`hil`.
"""

__version__ = "0.1.0"
