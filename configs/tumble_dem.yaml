# DEM tumbling case (docs/model.md §6): the rigid wheel rolling down a 24° granular slope.
# Run: cobrax tumble configs/tumble_dem.yaml [--duration S] [--out DIR]
# The bed is flat and gravity is tilted by slope_deg (docs/dem.md §3.1). The domain is 5 x 1 x 3 m as
# in the seed, but grains fill only up to bed.fill_height (settles to ~0.3 m, ~25k clumps at the
# seed's scale 0.02, i.e. 4 cm equivalent diameter). Set grains.scale smaller for the grain-size
# study (clump count grows as scale^-3; change bed.cache too).
domain: {length: 5.0, width: 1.0, height: 3.0}      # m
grains:
  template: triangular_flat    # DEM-Engine data/clumps/triangular_flat.csv (volume 4.2520508)
  scale: 0.02                  # template scale: spheres r = 0.8*scale, d_eq = 2.01*scale
  density: 2600.0              # kg/m^3
materials:                     # Hertz-Mindlin (DEM-Engine default); pair values = mean unless set
  terrain:  {E: 1.0e8, nu: 0.3, cor: 0.1, mu: 0.67, crr: 0.05}
  wheel:    {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}
  boundary: {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}   # floor and walls (not in seed)
pairs:
  wheel-terrain: {cor: 0.2, mu: 0.67}                 # crr: mean (0.035), as DEME defaults
wheel:
  radius: 0.20                 # m
  width: 0.12                  # m
  mass: 6.0                    # kg; I_yy = 0.75 m r^2, I_xx = I_zz = m(0.4 r^2 + w^2/12)
  omega: 0.7853981633974483    # rad/s, prescribed (pi/4)
  x0: 0.6                      # m, initial down-slope position of the axle
  drop_height: 0.005           # m, gap between rim and bed surface at release
  sides: 0                     # 0: smooth cylinder (docs/model.md §6); 12: the ring of 12 straight links
  link_radius: null            # m; with sides: a hollow hoop of capsule links of this radius
                               # (COBRA's links: 0.04) instead of a solid prism
bed:
  fill_height: 0.55            # m, top of the HCP lattice before settling
  spacing_factor: 2.7          # HCP pitch = 2.7 * scale (DEME WheelDPSimplified)
  settle_time: 2.0             # s, upper bound of settling under vertical gravity
  settle_dt: 5.0e-6            # s
  settle_v_tol: 0.01           # m/s: settled once every clump is slower (null: run settle_time)
  settle_min_time: 0.3         # s, settle at least this long
  settle_rebuild_every: 40     # steps between neighbour rebuilds while settling
  settle_skin: null            # m; null = 0.1 r_sphere (grown automatically on skin violation)
  settle_mu: null              # grain friction while settling (null: the terrain's mu); a
                               # low value (0-0.1) pours a denser bed, the run uses the real mu
  seed: 0                      # orientation RNG seed
  cache: beds/tumble_dem_bed.npz   # settled bed is saved here and reused if its metadata match
simulation:
  slope_deg: 24.0
  g: 9.8
  dt: 5.0e-6                   # s
  duration: 14.0               # s of driven rolling (after drop_time)
  drop_time: 0.5               # s with spin 0: the wheel settles onto the bed and the bed
                               # re-consolidates under the tilted gravity (~0.45 s on the test bed)
  rebuild_every: 40            # steps between neighbour-list rebuilds (seed CD frequency)
  v_cap: 20.0                  # m/s, velocity cap
  v_err: 35.0                  # m/s, error flag above this
  K: auto                      # neighbour slots per sphere: auto = 1.5 x the most candidates of any
                               # sphere in the bed + 2 (grown automatically on overflow)
  W: 12                        # cell window (grown automatically on overflow)
  skin: null                   # m; null = max(0.1 r_sphere, 2 * 3 m/s * rebuild_every * dt)
  stop_before_end: 0.3         # m: end the run once the axle is this close to the down-slope end
                               # wall (the wheel does not touch walls; grains pile there). null:
                               # run the whole duration
output:
  fps: 10.0
  snapshot_every: 1.0          # s
  checkpoint_every: 1.0        # s (resumable: rerun with the same config and --out)
