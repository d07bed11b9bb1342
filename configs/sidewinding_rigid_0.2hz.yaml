# Gait 1 at 0.2 Hz on the seed's rigid ground (Simscape law, docs/model.md §3).
name: sidewinding_rigid_gait1_0.2Hz
gait:
  preset: gait1          # A_pitch 40°, A_yaw 20°
  freq: 0.2
  phase_step_deg: 30     # k·π/6
  signs: alternate_pairs # + + − − ...: the seed's alternating sign convention
  t_settle: 2.0
  t_ramp: 1.0
terrain:
  model: rigid
  surface: {kind: flat}
  rigid: {k: 1.0e4, b: 1.0e3, w: 1.0e-3, mu_s: 0.5, mu_d: 0.3, v_crit: 1.0e-3}
sim:
  duration: 22.0
  dt: 1.0e-3
  log_rate: 500
output:
  dir: runs/sidewinding_rigid_0.2hz
