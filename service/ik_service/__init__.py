"""A networked inverse-kinematics service over zenoh (see ARCHITECTURE.md)."""

__version__ = "0.1.0"
