"""Contact mechanics: geometry, the Hertz–Mindlin / Hooke law, the Coulomb cap."""

from jaxgran.contact.geometry import ContactGeometry, pair_geometry, tangent, wall_geometry
from jaxgran.contact.laws import (
    ContactForce,
    contact_law,
    contact_scale,
    coulomb_cap,
    hertz_normal_force,
    mindlin_tangential_force,
)
from jaxgran.contact.model import ContactModel, ContactParams, contact_params

__all__ = [
    "ContactForce", "ContactGeometry", "ContactModel", "ContactParams", "contact_law",
    "contact_params", "contact_scale", "coulomb_cap", "hertz_normal_force",
    "mindlin_tangential_force", "pair_geometry", "tangent", "wall_geometry",
]
