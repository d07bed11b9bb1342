# Rigid tumbling (docs/model.md §6, R6): the seed's equivalent wheel (r 0.20 m, 6 kg) on a rigid 24°
# incline with the Simscape law (docs/model.md §3), friction μ = 0.6 > tan 24°: it cannot slip and
# travels ω r t = 2.20 m in 14 s. Set body.kind: ring for COBRA's closed 12-link ring, and
# motion.prescribed: false for free rolling. terrain.model may be rigid, compliant or scm.
name: tumble_rigid_wheel
model: body
slope_deg: 24.0
body: {kind: wheel, radius: 0.20, width: 0.12, mass: 6.0, n_links: 36, link_radius: 0.015}
motion: {omega: 0.7853981633974483, prescribed: true, lock_lateral: true}
terrain:
  model: rigid
  # implicit: false = the law exactly as written. The linearly implicit variant (the robot's default)
  # caps each contact's friction near m_e·u/dt, which lets a heavy body held on a slope creep
  # (+15 % distance here); the 6 kg wheel is stable with the explicit law at dt = 1e-3.
  rigid: {k: 1.0e4, b: 1.0e3, w: 1.0e-3, mu_s: 0.6, mu_d: 0.6, v_crit: 1.0e-3, implicit: false}
sim: {duration: 14.0, dt: 1.0e-3, log_rate: 100}
output: {dir: runs/tumble_rigid}
