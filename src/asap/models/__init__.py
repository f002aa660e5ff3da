"""Models shipped with asap, each in its own module with its parameters' provenance."""

from asap.models.cart_pendulum import cart_pendulum
from asap.models.glider import GliderParameters, glider, glider_physical, lumped_parameters
from asap.models.robotic_fish import physical_inputs, robotic_fish, virtual_inputs

__all__ = [
    "GliderParameters",
    "cart_pendulum",
    "glider",
    "glider_physical",
    "lumped_parameters",
    "physical_inputs",
    "robotic_fish",
    "virtual_inputs",
]
