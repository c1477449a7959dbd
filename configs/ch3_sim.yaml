# Thesis section 3.6: adaptive output-feedback synchronization (law 3.12, updates 3.13)
# of five planar two-link arms (3.35), Table 3.1, ring topology of Fig. 3.1.
name: ch3-sim
law: adaptive
model: planar2
dt: 0.001            # not stated for the simulations; 1 kHz as the experiments (sec. 2.2)
duration: 40.0       # not stated; read off the thesis's figures (docs/thesis.md)
integration: {method: heun, substeps: 1}   # Heun (ODE2) at 1 kHz, as the experiments; solver not stated
alpha: 0.01
sync: true           # delta_ij = 1 on every link; `elsync sim --no-sync` sets them to 0
units: {angle: deg}  # q0 and the desired trajectory below are in degrees

# (3.37): q_d = [22.92 sin(1.5t)(1-exp(-0.3t^3)), -11.45 + 22.92 sin(1.5t)(1-exp(-0.3t^3))] deg
desired:
  - {offset: 0.0,    terms: [{amp: 22.92, freq: 1.5, ramp: 0.3}]}
  - {offset: -11.45, terms: [{amp: 22.92, freq: 1.5, ramp: 0.3}]}

gains:
  k1: [6, 15]
  k2: [6, 6]
  k3: [60, 100]      # every link
  k4: [3, 1]
  gamma: [10, 5]
  gamma_theta: [80, 10, 10, 100, 100]   # Gamma_1
  gamma_b: [3, 8]                       # Gamma_2

# Table 3.1; estimates start at zero (theta_hat0, b_hat0 default to 0); q'(0) = 0.
agents:
  - {id: 1, q0: [30, 30], params: {p1: 2.355, p2: 0.2095, p3: 0.195, fd1: 5.3,  fd2: 1.1}}
  - {id: 2, q0: [10, 10], params: {p1: 3.473, p2: 0.193,  p3: 0.242, fd1: 4.2,  fd2: 1.5}}
  - {id: 3, q0: [40, 40], params: {p1: 3.105, p2: 0.3012, p3: 0.241, fd1: 4.9,  fd2: 1.24}}
  - {id: 4, q0: [20, 20], params: {p1: 2.734, p2: 0.412,  p3: 0.322, fd1: 4.73, fd2: 1.62}}
  - {id: 5, q0: [50, 0],  params: {p1: 3.207, p2: 0.212,  p3: 0.293, fd1: 4.89, fd2: 1.23}}

# Fig. 3.1 ring, delays (3.38) in seconds; `from` j sends to `to` i, delay T_ij.
links:
  - {from: 3, to: 1, delay: {mean: 0.10, amp: 0.06, freq: 1.0}}
  - {from: 1, to: 4, delay: {mean: 0.12, amp: 0.05, freq: 0.5}}
  - {from: 4, to: 2, delay: {mean: 0.15, amp: 0.14, freq: 0.3}}
  - {from: 2, to: 5, delay: {mean: 0.08, amp: 0.02, freq: 0.5}}
  - {from: 5, to: 3, delay: {mean: 0.30, amp: 0.20, freq: 0.4}}

# Fig. 3.2 shows the disturbance only as a figure: a rectangular pulse of 5 N m is used
# (docs/thesis.md), on link 2 of robot 4 for t in [25, 26) s.
disturbances:
  - {agent: 4, axis: 2, start: 25.0, stop: 26.0, amplitude: 5.0}
