"""The Quanser device protocol (DESIGN §9), ROS-free: plain TCP, no framing or handshake.

The server sends one sample every 2 ms whether or not the client sends: four big-endian
float64 ``(x_raw m, θ_raw rad, ẋ m/s, θ̇ rad/s)``. The client sends one big-endian
float64, volts; the server holds the last value it received and clips at ±10 V.
"""
import struct

DEFAULT_PORT = 9095
DEVICE_PERIOD = 0.002                 # s between samples of the 500 Hz server build
SAMPLE = struct.Struct(">4d")         # x_raw, theta_raw, x_dot, theta_dot
COMMAND = struct.Struct(">d")         # volts
SAMPLE_SIZE = SAMPLE.size             # 32
COMMAND_SIZE = COMMAND.size           # 8


def pack_sample(x_raw, theta_raw, x_dot, theta_dot):
    """The 32 bytes of one device sample."""
    return SAMPLE.pack(x_raw, theta_raw, x_dot, theta_dot)


def unpack_sample(data):
    """(x_raw, θ_raw, ẋ, θ̇) of 32 bytes."""
    return SAMPLE.unpack(data)


def pack_command(volts):
    """The 8 bytes of one voltage command."""
    return COMMAND.pack(volts)


def unpack_command(data):
    """The volts of 8 bytes."""
    return COMMAND.unpack(data)[0]
