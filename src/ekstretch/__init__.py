"""ekstretch: automated electrokinetic stretcher with a physics digital twin."""

__version__ = "0.1.0"

