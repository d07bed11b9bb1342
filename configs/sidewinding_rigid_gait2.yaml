# Gait 2 at 0.3 Hz on the seed's rigid ground (Simscape law, docs/model.md §3).
name: sidewinding_rigid_gait2_0.3Hz
gait:
  preset: gait2          # A_pitch 60°, A_yaw 30°
  freq: 0.3
  phase_step_deg: 30     # k·π/6
  signs: alternate_pairs # + + − − ...: the seed's alternating sign convention
  t_settle: 2.0
  t_ramp: 1.0
terrain:
  model: rigid
  surface: {kind: flat}
  rigid: {k: 1.0e4, b: 1.0e3, w: 1.0e-3, mu_s: 0.5, mu_d: 0.3, v_crit: 1.0e-3}
sim:
  duration: 15.5
  dt: 1.0e-3
  log_rate: 500
output:
  dir: runs/sidewinding_rigid_gait2
