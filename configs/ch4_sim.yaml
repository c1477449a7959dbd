# Thesis section 4.6: robust, model-free output-feedback synchronization (law 4.13,
# disturbance update 4.14-4.15) of five planar two-link arms, topology and delays as ch3-sim.
name: ch4-sim
law: robust
model: planar2
dt: 0.001            # not stated; 1 kHz as the experiments (sec. 2.2)
duration: 40.0       # not stated; read off the thesis's figures (docs/thesis.md)
integration: {method: heun, substeps: 1}   # solver not stated; Heun at 1 kHz (docs/thesis.md)
alpha: 0.01
sync: true
units: {angle: deg}

# (3.37), as in chapter 3
desired:
  - {offset: 0.0,    terms: [{amp: 22.92, freq: 1.5, ramp: 0.3}]}
  - {offset: -11.45, terms: [{amp: 22.92, freq: 1.5, ramp: 0.3}]}

gains:
  k1: [12, 12]
  k2: [5, 5]
  kf: [50, 50]
  k3: [400, 300]
  k4: [3, 1]
  gamma: [30, 30]
  beta: [50, 50]
  gamma_b: [0.5, 0.5]   # Gamma of (4.14)

# Plant parameters: Table 3.1 (the thesis reuses the chapter 3 arms, "as ch3-sim").
# Initial positions of section 4.6; q'(0) = 0; b_hat(0) = 0.
agents:
  - {id: 1, q0: [5, 30],  params: {p1: 2.355, p2: 0.2095, p3: 0.195, fd1: 5.3,  fd2: 1.1}}
  - {id: 2, q0: [30, 10], params: {p1: 3.473, p2: 0.193,  p3: 0.242, fd1: 4.2,  fd2: 1.5}}
  - {id: 3, q0: [20, 40], params: {p1: 3.105, p2: 0.3012, p3: 0.241, fd1: 4.9,  fd2: 1.24}}
  - {id: 4, q0: [40, 20], params: {p1: 2.734, p2: 0.412,  p3: 0.322, fd1: 4.73, fd2: 1.62}}
  - {id: 5, q0: [15, 0],  params: {p1: 3.207, p2: 0.212,  p3: 0.293, fd1: 4.89, fd2: 1.23}}

links:
  - {from: 3, to: 1, delay: {mean: 0.10, amp: 0.06, freq: 1.0}}
  - {from: 1, to: 4, delay: {mean: 0.12, amp: 0.05, freq: 0.5}}
  - {from: 4, to: 2, delay: {mean: 0.15, amp: 0.14, freq: 0.3}}
  - {from: 2, to: 5, delay: {mean: 0.08, amp: 0.02, freq: 0.5}}
  - {from: 5, to: 3, delay: {mean: 0.30, amp: 0.20, freq: 0.4}}

# Figure-only in the thesis: a 5 N m rectangular pulse on link 2 of robot 4, t in [20, 22) s (docs/thesis.md).
disturbances:
  - {agent: 4, axis: 2, start: 20.0, stop: 22.0, amplitude: 5.0}
