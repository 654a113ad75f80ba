"""The simulated robot: rigid-body plant, disturbance, drive and IMU simulators, the wire side (rig)."""
