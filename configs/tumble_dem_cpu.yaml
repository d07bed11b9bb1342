# The wheel of configs/tumble_dem.yaml on a small CPU bed (tests/test_dem_physics.py,
# experiments/tumbling_terrains.py --quick): 0.8 x 0.24 m, filled to 0.13 m (~230 clumps of the
# seed's 4 cm grains, ~9 cm deep once settled), softened to E = 1e7 Pa so that the DEM step can be
# 2.5e-4 s (~0.18 of the Rayleigh time of a 16 mm sphere; docs/dem.md §3.3), 4 sub-steps per
# 1 ms wheel step.
#   cobrax tumble configs/tumble_dem_cpu.yaml      (a few minutes on a CPU)
name: tumble_dem_cpu
slope_deg: 24.0
frame: tilted_gravity
body: {kind: wheel, radius: 0.20, width: 0.12, mass: 6.0, n_links: 36, link_radius: 0.015}
motion:
  omega: 0.7853981633974483
  prescribed: true
  lock_lateral: true
  x0: 0.25                     # m (the bed spans x = 0..0.8 m)
  drop_time: 0.3
  drop_height: 0.0
terrain:
  model: dem
  dem:
    size: [0.8, 0.24]
    center: [0.4, 0.0]
    depth: 0.13
    grains: {template: triangular_flat, scale: 0.02, density: 2600.0}
    materials: {terrain: {E: 1.0e7}}
    dt: 2.5e-4
    rebuild_every: 20
    K: 24
    W: 10
    skin: 0.008
    bed:
      spacing_factor: 2.45
      settle_time: 1.5
      settle_dt: 2.5e-4
      settle_v_tol: 0.01
      settle_min_time: 0.3
      settle_rebuild_every: 20
      settle_skin: 0.012
      cache: beds/tumble_dem_cpu_bed.npz
sim: {duration: 0.5, dt: 1.0e-3, log_rate: 200, checkpoint_every: 0.1}
output: {dir: runs/tumble_dem_cpu, plot: false}
