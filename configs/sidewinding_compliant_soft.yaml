# Gait 1 at 0.4 Hz on the compliant law with a soft, sand-like set (per link):
#   k_n 2e3 N/m (≈5 mm sinkage), d_n 60 N·s/m (heavily damped, little rebound, like the seed's
#   restitution 0.02), k_t 1e3 N/m and d_t 20 N·s/m (compliant shear), μ 0.45, α 10 1/s.
name: sidewinding_compliant_soft_gait1_0.4Hz
gait: {preset: gait1, freq: 0.4, phase_step_deg: 30, signs: alternate_pairs, t_settle: 2.0, t_ramp: 1.0}
terrain:
  model: compliant
  surface: {kind: flat}
  compliant: {k_n: 2.0e3, d_n: 60.0, k_t: 1.0e3, d_t: 20.0, mu: 0.45, alpha: 10.0, eps_v: 1.0e-3}
sim: {duration: 12.0, dt: 1.0e-3, log_rate: 500}
output: {dir: runs/sidewinding_compliant_soft}
