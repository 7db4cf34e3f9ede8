"""A networked inverse-kinematics service over zenoh (see DESIGN.md)."""

__version__ = "0.1.0"
