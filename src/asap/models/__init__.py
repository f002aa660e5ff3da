"""Models shipped with asap, each in its own module with its parameters' provenance."""

from asap.models.cart_pendulum import cart_pendulum

__all__ = ["cart_pendulum"]
