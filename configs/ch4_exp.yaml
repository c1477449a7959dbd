# Thesis section 4.7: the robust law (4.13)-(4.15) in task space (4.7) on three Touch devices,
# first three joints (model touch3, elbow angle absolute as OpenHaptics reports it), ring of
# Fig. 3.11 with the delays (3.42).
name: ch4-exp
law: robust_task
model: touch3
dt: 0.001            # the experiments' 1 kHz servo rate (sec. 2.2)
duration: 30.0       # not stated (SPEC)
integration: {method: heun, substeps: 1}
alpha: 100
sync: true
units: {angle: rad, length: mm}   # the desired trajectory below is in mm, as (4.39)

# (4.39): x_d = [40 cos(0.1 pi t), -20 - 30 sin(0.2 pi t), -20] mm, in the Touch's frame
# (x right, y up, z toward the user; origin per elsync_rt/models/touch3.py).
desired:
  - {offset: 0.0,   terms: [{amp: 40.0,  freq: 0.3141592653589793, wave: cos}]}
  - {offset: -20.0, terms: [{amp: -30.0, freq: 0.6283185307179586}]}
  - -20.0

# The thesis's gains are k1=[4 4 4] k2=[7 6 6] kf=[500]*3 k3=[190]*3 k4=[0.5 0.5 0.1]
# gamma=[20]*3 beta=[100]*3 Gamma=[100]*3 alpha=100. On the documented touch3 model (tip
# inertia ~0.06 kg, gravity ~0.7 N at the tip) they do NOT converge with sync on under either
# unit convention (tools/tune_exp_gains.py): in N and m the delayed coupling k3 = 190 N/m
# destabilizes the network (errors of 300 mm, command 178 N against the 3.3 N limit; sync off
# converges but commands 13 N); in N and mm every force is 1000x larger still. Scaling the
# torque gains (gamma, beta, Gamma, k3, k4) down by 10-1000x does not help: the local loop
# loses its damping. The gains below come from a random search (tools/tune_exp_gains.py and
# the note) under three constraints: the error settles within 3 mm, the command stays under
# 3.3 N, and sync shrinks the early spread. Lengths in m, forces in N.
gains:
  k1: [9, 9, 9]
  k2: [2.7, 2.7, 2.7]
  kf: [500, 500, 500]        # thesis value
  k3: [1.6, 1.6, 1.6]
  k4: [0.32, 0.32, 0.32]
  gamma: [0.9, 0.9, 0.9]
  beta: [9, 9, 9]
  gamma_b: [43, 43, 43]      # Gamma of (4.14)

# Simulated Touch devices driven by Cartesian force (HD_CURRENT_FORCE), like the thesis's
# experiment; force limit: the Touch's nominal peak force 3.3 N per axis.
device: {type: sim, mode: cartesian, force_limit: [3.3, 3.3, 3.3]}

# Initial joint angles are not given; postures near the workspace centre (0, 1.03, 0.55) rad.
agents:
  - {id: 1, q0: [0.10, 0.90, 0.50], address: "127.0.0.1:47011"}
  - {id: 2, q0: [-0.15, 1.10, 0.65], address: "127.0.0.1:47012"}
  - {id: 3, q0: [0.05, 0.95, 0.40], address: "127.0.0.1:47013"}

links:
  - {from: 2, to: 1, delay: {mean: 0.100, amp: 0.05, freq: 0.2}}
  - {from: 3, to: 2, delay: {mean: 0.080, amp: 0.02, freq: 0.5}}
  - {from: 1, to: 3, delay: {mean: 0.095, amp: 0.03, freq: 0.25}}

# Figure-only in the thesis: a 0.5 N rectangular pulse on robot 2, y axis, t in [20, 22) s (SPEC).
disturbances:
  - {agent: 2, axis: y, start: 20.0, stop: 22.0, amplitude: 0.5}
