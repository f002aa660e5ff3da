"""The version of asap."""

__version__ = "0.1.0"
