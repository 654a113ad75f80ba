"""The simulated AGRO: rigid-body plant, disturbance, actuator/sensor simulators, runners.

May import :mod:`firmware_py` (model, parameters, the firmware under test);
the firmware never imports this package.
"""
