# Thesis section 5.6: task-space synchronization of three redundant planar 3-link arms
# (law 5.16, filter 5.2-5.4), Table 5.1, Fig. 3.11 ring, delays (5.27), sub-task (5.29).
name: ch5-sim
law: redundant
model: planar3
dt: 0.001            # not stated; 1 kHz as the experiments (sec. 2.2)
duration: 30.0       # not stated in the thesis; our choice (docs/thesis.md)
integration: {method: heun, substeps: 1}
alpha: 15
sync: true
units: {angle: rad, length: m}

# The thesis's (5.28), x_d = [0.6 + 0.1 cos t, 0.9 - 0.1 sin t] m, has |x_d| >= 0.98 m, out of
# reach of all three arms (reach 0.70 / 0.90 / 0.85 m) and is rejected by the loader. This
# scenario keeps its shape (a circle of radius 0.05 m, same frequency and direction) at a
# centre all three arms reach: x_d = [0.30 + 0.05 cos t, 0.40 - 0.05 sin t] m (docs/thesis.md).
desired:
  - {offset: 0.30, terms: [{amp: 0.05, freq: 1.0, wave: cos}]}
  - {offset: 0.40, terms: [{amp: -0.05, freq: 1.0}]}

gains:
  k1: [0.5, 0.5]
  k2: [2, 2]
  kf: [50, 50]
  k3: [35, 35]
  k4: [60, 60]
  gamma: [3, 3]
  gamma_y: [0.01, 0.01]   # Gamma of (5.16), the ||Y||^2 robustness gain

# (5.29): g(q) = -2 (q3 - q2 + 0.5 q1) [1, -1, 1]'
subtask: {weights: [0.5, -1, 1], direction: [1, -1, 1], gain: 2}

# Table 5.1. Link lengths known; the other parameters are best guesses off by +20 %, +30 %,
# +15 % (robots 1, 2, 3): "estimated incorrectly by" is read as over-estimated.
# Initial joint angles are not given in the thesis: our choice, in rad; q'(0) = 0.
agents:
  - id: 1
    q0: [0.3, 1.0, 0.8]
    params: {p1: 0.4752, p2: 0.12, p3: 0.108, beta1: 1.2684, beta2: 0.3884, beta3: 0.045, fd1: 5.3, fd2: 2.4, fd3: 1.1}
    geometry: [0.2, 0.25, 0.25]
    params_hat_scale: 1.20
  - id: 2
    q0: [0.5, 0.6, 0.9]
    params: {p1: 0.32, p2: 0.0819, p3: 0.0725, beta1: 0.8528, beta2: 0.2587, beta3: 0.0304, fd1: 4.6, fd2: 1.9, fd3: 0.8}
    geometry: [0.3, 0.3, 0.3]
    params_hat_scale: 1.30
  - id: 3
    q0: [0.1, 1.3, 0.4]
    params: {p1: 0.5666, p2: 0.1594, p3: 0.1442, beta1: 1.4993, beta2: 0.485, beta3: 0.0626, fd1: 4.8, fd2: 1.6, fd3: 1.2}
    geometry: [0.25, 0.35, 0.25]
    params_hat_scale: 1.15

# Fig. 3.11 ring: 2 -> 1, 3 -> 2, 1 -> 3; delays (5.27).
links:
  - {from: 2, to: 1, delay: {mean: 0.10, amp: 0.06, freq: 1.0}}
  - {from: 3, to: 2, delay: {mean: 0.12, amp: 0.05, freq: 0.5}}
  - {from: 1, to: 3, delay: {mean: 0.15, amp: 0.14, freq: 0.3}}
