"""I/O for the firmware: CAN buses, motor-driver protocols, the MAVLink IMU, flight logs.

Drivers know nothing about control laws. Each device kind has one small interface
(:class:`drivers.imu.ImuSource`, :class:`drivers.motor.MotorDriver`) with a real
implementation and a simulated peer that pass the same tests.
"""
