"""Particle-resolved DEM granular bed (3-sphere clumps, DEM-Engine Hertz–Mindlin law) with an
analytic cylinder wheel, for the tumbling case (docs/model.md §6, docs/dem.md).

Modules: ``materials`` (pair coefficients), ``clumps`` (templates, quaternions), ``contact``
(force law), ``neighbors`` (cell/neighbour list), ``wheel`` (cylinder), ``simulate`` (step and
time loop), ``bed`` (HCP fill, settling, npz IO), ``tumble`` (run driver), ``sensitivity``
(forward-mode derivatives).
"""
