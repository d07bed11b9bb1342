# Gait 1 at 0.4 Hz on the compliant contact-implicit law (docs/model.md §4), stiff ("rigid-like") set.
# The seed gives no values; these are per link (split over its 3 contact spheres):
#   k_n 1e4 N/m (≈1 mm sinkage under the robot's weight), d_n 100 N·s/m (ζ≈0.2 per link),
#   k_t 5e3 N/m, d_t 50 N·s/m, μ 0.45 (the seed's robot–soil friction), α 20 1/s, ε_v 1 mm/s.
name: sidewinding_compliant_gait1_0.4Hz
gait: {preset: gait1, freq: 0.4, phase_step_deg: 30, signs: alternate_pairs, t_settle: 2.0, t_ramp: 1.0}
terrain:
  model: compliant
  surface: {kind: flat}
  compliant: {k_n: 1.0e4, d_n: 100.0, k_t: 5.0e3, d_t: 50.0, mu: 0.45, alpha: 20.0, eps_v: 1.0e-3}
sim: {duration: 12.0, dt: 1.0e-3, log_rate: 500}
output: {dir: runs/sidewinding_compliant}
