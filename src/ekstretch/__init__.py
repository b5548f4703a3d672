"""ekstretch: automated electrokinetic stretcher with a physics digital twin."""

__all__ = ["__version__"]

__version__ = "0.1.0"
