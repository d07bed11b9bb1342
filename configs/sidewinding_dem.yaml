# Gait 1 at 0.4 Hz on a DEM granular bed (cobrax/dem/ground.py, docs/dem.md §4): the links are
# capsules pressing on 3-sphere clumps with the grains' own Hertz-Mindlin law, 200 DEM sub-steps
# of 5 us per 1 ms robot step. Sized for a GPU: a 2.4 m x 2.0 m bed of the tumbling case's grains
# (triangular_flat, scale 0.02: 4 cm clumps), filled to 0.15 m (5,544 clumps in the HCP fill);
# the bed is settled once (at most 2 s of DEM time) and cached in terrain.dem.bed.cache.
#
# On a CPU, a coarse, soft bed (about 270 clumps of 8 cm, E 1e7 Pa, 10 sub-steps of 0.1 ms per
# robot step; about 0.25 s of wall time per robot step on 2 shared cores):
#   cobrax simulate configs/sidewinding_dem.yaml --duration 2 --out runs/sidewinding_dem_cpu \
#     --set terrain.dem.grains.scale=0.04 --set terrain.dem.size=[2.2,0.7] \
#     --set terrain.dem.depth=0.2 --set terrain.dem.materials.terrain.E=1.0e7 \
#     --set terrain.dem.dt=1.0e-4 --set terrain.dem.bed.settle_dt=1.0e-4 \
#     --set terrain.dem.bed.cache=beds/sidewinding_dem_cpu_bed.npz \
#     --set gait.t_settle=0.5 --set gait.t_ramp=0.5
# (experiments/sidewinding_dem.py --cpu runs that case and plots it).
name: sidewinding_dem_gait1_0.4Hz
gait: {preset: gait1, freq: 0.4, phase_step_deg: 30, signs: alternate_pairs, t_settle: 2.0, t_ramp: 1.0}
terrain:
  model: dem
  dem:
    size: [2.4, 2.0]           # m, bed length (x) and width (y); the robot lies along +x from init.pos
    center: [0.8, 0.0]         # m, world xy of the bed centre (under the robot's middle)
    depth: 0.15                # m, top of the HCP lattice before settling
    grains: {template: triangular_flat, scale: 0.02, density: 2600.0}
    materials:                 # Hertz-Mindlin (DEM-Engine default); wheel = the robot's links
      terrain:  {E: 1.0e8, nu: 0.3, cor: 0.1, mu: 0.67, crr: 0.05}
      wheel:    {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}
      boundary: {E: 1.0e9, nu: 0.3, cor: 0.4, mu: 0.6,  crr: 0.02}
    pairs:
      wheel-terrain: {cor: 0.2, mu: 0.67}
    walls: true                # side walls around the bed (the floor z = 0 always)
    dt: 5.0e-6                 # s, DEM sub-step; must divide sim.dt
    rebuild_every: 40          # sub-steps between neighbour rebuilds (divides the 200 sub-steps)
    K: auto                    # neighbour slots per sphere, fitted to the settled bed
    W: 12                      # cell window
    skin: null                 # m; null: max(0.1 r_sphere, 2 * 3 m/s * rebuild_every * dt)
    v_cap: 20.0                # m/s
    v_err: 35.0                # m/s: a faster grain flags the run (diverged)
    bed:
      spacing_factor: 2.7      # HCP pitch = 2.7 * scale
      settle_time: 2.0         # s, upper bound
      settle_dt: 5.0e-6        # s
      settle_v_tol: 0.01       # m/s
      settle_min_time: 0.3     # s
      seed: 0
      cache: beds/sidewinding_dem_bed.npz
sim:
  duration: 12.0
  dt: 1.0e-3
  log_rate: 500
  init: {pos: [0.0, 0.0]}      # head; height: on the bed's highest grain
output: {dir: runs/sidewinding_dem}
