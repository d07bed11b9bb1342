"""Particle-resolved DEM granular bed (3-sphere clumps, DEM-Engine Hertz–Mindlin law) as a ground
model for the robot and the tumbling body (docs/model.md §6, docs/dem.md).

Modules: ``materials`` (pair coefficients), ``clumps`` (templates, quaternions), ``contact``
(force law), ``neighbors`` (cell/neighbour list), ``simulate`` (step and time loop), ``bed`` (HCP
fill, settling, npz IO), ``ground`` (the ``terrain.dem`` config, the settled bed of a config, the
bed as a :class:`cobrax.contact.base.GroundModel` with moving capsule bodies), ``sensitivity``
(forward-mode derivatives of a tumbling body's descent).
"""
