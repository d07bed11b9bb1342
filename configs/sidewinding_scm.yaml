# Gait 1 at 0.4 Hz on SCM seed sand (docs/model.md §5): the README's main job.
# 9 m x 8 m grid at 2 cm, bulldozing 25°, flow 1.0, 2 erosion iterations, 3 propagation rings.
name: sidewinding_scm_gait1_0.4Hz
gait: {preset: gait1, freq: 0.4, phase_step_deg: 30, signs: alternate_pairs, t_settle: 2.0, t_ramp: 1.0}
terrain:
  model: scm
  scm:
    soil: seed_sand        # K_phi 0.05e6, K_c 25, n 0.6, c 25 Pa, phi 28°, k 0.04 m, K 2.5e6, R 5e3
    size: [9.0, 8.0]
    spacing: 0.02
    center: [0.0, 0.0]
    window: auto           # nodes per side of each link's window: fitted to the link (9, 0.18 m)
    bulldozing: {enabled: true, erosion_angle: 25.0, flow_factor: 1.0, iterations: 2, rings: 3}
sim: {duration: 12.0, dt: 1.0e-3, log_rate: 500}
output: {dir: runs/sidewinding_scm}
