"""wadc: wide-area damping control of wind-integrated power grids."""
__version__ = "0.1.0"
