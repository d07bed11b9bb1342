# The seed's equivalent rigid wheel (r 0.20 m, 6 kg, I_yy = 0.75 m r^2) rolling down the seed's 24°
# granular slope (docs/model.md §6, docs/dem.md §4): the rigid-body tumbler of cobrax/tumbling.py
# on the DEM bed, the same bed, sections and summary as COBRA's ring (configs/tumble_ring_dem.yaml).
# The wheel is a fine ring of 36 capsules (radius 15 mm) whose outer envelope has the wheel's
# perimeter 2 pi r, so a no-slip roll covers omega r t; on the grains it is as narrow as its
# capsules (3 cm), not the seed's 12 cm cylinder. A GPU job, resumable:
#   cobrax tumble configs/tumble_dem.yaml --max-wall 480   # rerun until "complete": true
# The small CPU variant is configs/tumble_dem_cpu.yaml.
name: tumble_dem
slope_deg: 24.0
frame: tilted_gravity          # flat bed, gravity g (sin 24°, 0, -cos 24°); down-slope is +x
body: {kind: wheel, radius: 0.20, width: 0.12, mass: 6.0, n_links: 36, link_radius: 0.015}
motion:
  omega: 0.7853981633974483    # rad/s, prescribed (pi/4)
  prescribed: true
  lock_lateral: true           # the wheel's axle stays across the slope
  x0: 0.6                      # m: wheel centre x (the bed spans x = 0..5 m)
  drop_time: 0.5               # s with the spin held at 0: the wheel settles onto the bed and
                               # the bed takes the tilted load (~0.45 s, tests/test_dem_physics.py)
  drop_height: 0.005           # m, gap between the wheel and the highest grain under it
terrain:
  model: dem
  dem:
    size: [5.0, 1.0]           # m, bed length along the slope (x) and width (y)
    center: [2.5, 0.0]         # m
    depth: 0.55                # m, top of the HCP lattice before settling (settles to ~0.3 m,
                               # ~23k clumps of the seed's 4 cm grains)
    grains:
      template: triangular_flat  # DEM-Engine data/clumps/triangular_flat.csv (volume 4.2520508)
      scale: 0.02              # template scale: spheres r = 0.8*scale, d_eq = 2.01*scale
      density: 2600.0          # kg/m^3
    materials:                 # Hertz-Mindlin (DEM-Engine default); pair values = mean unless set
      terrain:  {E: 1.0e8, nu: 0.3, cor: 0.1, mu: 0.67, crr: 0.05}
      wheel:    {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}
      boundary: {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}   # floor and walls (not in seed)
    pairs:
      wheel-terrain: {cor: 0.2, mu: 0.67}               # crr: mean (0.035), as DEME defaults
    walls: true
    dt: 5.0e-6                 # s, DEM sub-step: 200 per wheel step
    rebuild_every: 40          # sub-steps between neighbour rebuilds (seed CD frequency)
    K: auto                    # neighbour slots per sphere: 1.5 x the most candidates + 2
    W: 12
    skin: null                 # m; null = max(0.1 r_sphere, 2 * 3 m/s * rebuild_every * dt)
    v_cap: 20.0
    v_err: 35.0
    bed:
      spacing_factor: 2.7      # HCP pitch = 2.7 * scale (DEME WheelDPSimplified)
      settle_time: 2.0         # s, upper bound of settling under vertical gravity
      settle_dt: 5.0e-6
      settle_v_tol: 0.01       # m/s: settled once every clump is slower
      settle_min_time: 0.3
      settle_rebuild_every: 40
      settle_mu: null          # grain friction while settling (null: the terrain's mu)
      seed: 0
      cache: beds/tumble_dem_bed.npz   # the settled bed is saved here and reused if it matches
sim:
  duration: 14.0               # s of drive (after motion.drop_time)
  dt: 1.0e-3                   # s, the wheel's step
  log_rate: 200                # Hz: one frame = 5 ms, ground force averaged over it
  gravity: 9.8
  checkpoint_every: 1.0        # s
output: {dir: runs/tumble_dem}
