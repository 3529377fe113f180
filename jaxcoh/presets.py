"""The parameter presets as plain numbers (no JAX): rutile TiO2 in air, the seed's.

:class:`jaxcoh.Params` builds its arrays from these; the case-file checks read them
before JAX is imported. The values and their sources: docs/physics.md, section 4.3.
"""

from __future__ import annotations

BOLTZMANN = 1.380649e-23  # J/K

#: Rutile TiO2 in air at 20 C (docs/physics.md 4.3); gravity and air current set per dim.
TIO2_AIR = dict(
    restitution=0.9,
    friction=0.3,
    hamaker=1.5e-19,
    contact_distance=0.4e-9,
    youngs_modulus=230e9,
    poisson_ratio=0.27,
    particle_density=4230.0,
    fluid_viscosity=1.81e-5,
    fluid_density=1.2,
    porosity=0.0,
    temperature=293.15,
    mean_free_path=0.068e-6,
    stick_temperature=0.1,
)

#: The seed paper's values where they differ from TIO2_AIR.
SEED_VALUES = dict(restitution=0.9, contact_distance=0.02e-9)


def preset_values(preset: str) -> dict:
    """The scalar values of the preset ``"tio2"`` or ``"seed"`` (a new dict)."""
    values = dict(TIO2_AIR)
    if preset == "seed":
        values.update(SEED_VALUES)
    return values
