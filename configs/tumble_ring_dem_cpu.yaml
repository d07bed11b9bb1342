# The ring of configs/tumble_ring_dem.yaml on a tiny CPU bed (tests/test_tumbling_dem.py,
# experiments/tumbling_terrains.py --quick): 1.0 x 0.24 m, coarse grains (scale 0.04: 8 cm
# clumps, ~40 of them) softened to E = 1e7 Pa so the DEM step can be 5e-4 s (~0.18 of the
# Rayleigh time of a 32 mm sphere; docs/dem.md §3.3), 2 sub-steps per 1 ms ring step.
#   cobrax tumble configs/tumble_ring_dem_cpu.yaml     (about a minute on a CPU)
name: tumble_ring_dem_cpu
model: body
slope_deg: 24.0
frame: tilted_gravity
body: {kind: ring, n_links: 12, link_radius: 0.04, length: 1.7, mass: 6.0}
motion:
  omega: 0.7853981633974483
  prescribed: true
  lock_lateral: true           # the bed is only 0.24 m wide
  x0: 0.35                     # m (the bed spans x = 0..1 m)
  drop_time: 0.2
  drop_height: 0.002
terrain:
  model: dem
  dem:
    size: [1.0, 0.24]
    center: [0.5, 0.0]
    depth: 0.2
    grains: {template: triangular_flat, scale: 0.04, density: 2600.0}
    materials: {terrain: {E: 1.0e7}}
    dt: 5.0e-4
    rebuild_every: 20
    K: 24
    W: 10
    skin: 0.016
    bed:
      spacing_factor: 2.45
      settle_time: 1.5
      settle_dt: 5.0e-4
      settle_v_tol: 0.01
      settle_min_time: 0.3
      settle_rebuild_every: 20
      settle_skin: 0.024
      cache: beds/tumble_ring_dem_cpu_bed.npz
sim: {duration: 0.6, dt: 1.0e-3, log_rate: 100, checkpoint_every: 0.1}
output: {dir: runs/tumble_ring_dem_cpu, plot: false}
