# COBRA's closed 12-link ring (head latched to tail) rolling down the seed's 24° granular slope
# (docs/model.md §6, docs/dem.md §4): the rigid-body tumbler of cobrax/tumbling.py on the DEM bed
# of configs/tumble_dem.yaml (5 x 1 m, filled to 0.55 m: ~23k clumps of the seed's 4 cm grains,
# the same bed cache). The bed is flat and gravity is tilted by slope_deg (frame: tilted_gravity);
# the ring is dropped onto the bed with its spin held at 0 for motion.drop_time, then turned at
# the prescribed ω for sim.duration. A GPU job, resumable:
#   cobrax tumble configs/tumble_ring_dem.yaml --max-wall 480   # rerun until "complete": true
# The tiny CPU variant is configs/tumble_ring_dem_cpu.yaml.
name: tumble_ring_dem
model: body                    # the rigid-body tumbler; the ground is terrain.model
slope_deg: 24.0
frame: tilted_gravity          # flat bed, gravity g (sin 24°, 0, -cos 24°); down-slope is +x
body: {kind: ring, n_links: 12, link_radius: 0.04, length: 1.7, mass: 6.0}
motion:
  omega: 0.7853981633974483    # rad/s, prescribed (pi/4)
  prescribed: true
  lock_lateral: false          # the ring may drift across the slope
  x0: 0.6                      # m: ring centre x (the bed spans x = 0..5 m)
  drop_time: 0.5               # s with the spin held at 0: the ring settles onto the bed and
                               # the bed takes the tilted load (~0.45 s, tests/test_dem_physics.py)
  drop_height: 0.005           # m, gap between the ring and the highest grain under it
terrain:
  model: dem
  dem:
    size: [5.0, 1.0]           # m, bed length along the slope (x) and width (y)
    center: [2.5, 0.0]         # m
    depth: 0.55                # m, top of the HCP lattice before settling (settles to ~0.3 m)
    grains: {template: triangular_flat, scale: 0.02, density: 2600.0}
    materials:                 # Hertz-Mindlin (DEM-Engine default); wheel = the ring's links
      terrain:  {E: 1.0e8, nu: 0.3, cor: 0.1, mu: 0.67, crr: 0.05}
      wheel:    {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}
      boundary: {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}
    pairs:
      wheel-terrain: {cor: 0.2, mu: 0.67}
    walls: true
    dt: 5.0e-6                 # s, DEM sub-step: 200 per robot step
    rebuild_every: 40          # sub-steps between neighbour rebuilds
    K: auto
    W: 12
    skin: null
    v_cap: 20.0
    v_err: 35.0
    bed:                       # as configs/tumble_dem.yaml: the same settled bed
      spacing_factor: 2.7
      settle_time: 2.0
      settle_dt: 5.0e-6
      settle_v_tol: 0.01
      settle_min_time: 0.3
      settle_rebuild_every: 40
      seed: 0
      cache: beds/tumble_dem_bed.npz
sim:
  duration: 14.0               # s of drive (after motion.drop_time)
  dt: 1.0e-3                   # s, the ring's step
  log_rate: 200                # Hz: one frame = 5 ms, ground force averaged over it
  gravity: 9.8                 # as configs/tumble_dem.yaml
  checkpoint_every: 1.0        # s
output: {dir: runs/tumble_ring_dem}
