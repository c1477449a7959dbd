# Thesis section 3.7: the adaptive law (3.12)-(3.13) on three Touch devices, first two joints
# (model touch2, (3.39)-(3.40) with the SPEC's cos^2 fix), ring of Fig. 3.11, delays (3.42).
name: ch3-exp
law: adaptive
model: touch2
dt: 0.001            # the experiments' 1 kHz servo rate (sec. 2.2)
duration: 30.0       # not stated (SPEC)
integration: {method: heun, substeps: 1}
alpha: 100
sync: true
units: {angle: deg}

# (3.41): q_d = [14.32 sin(0.4t)(1-exp(-0.3t^3)), 14.32 + 8.59 sin(0.4t)(1-exp(-0.3t^3))] deg
desired:
  - {offset: 0.0,   terms: [{amp: 14.32, freq: 0.4, ramp: 0.3}]}
  - {offset: 14.32, terms: [{amp: 8.59,  freq: 0.4, ramp: 0.3}]}

# The thesis's gains are k1=[3 3] k2=[12 10] k3=[3 5] k4=[0.1 0.1] gamma=[0.5 0.8] alpha=100
# Gamma_1=[70 1 1 1] Gamma_2=[0.5 3]. On the documented touch2 model (inertias ~1e-3 kg m^2,
# gravity 0.1 N m, almost no friction) they do NOT converge under either unit convention
# (tools/tune_exp_gains.py): read as N m, sync on diverges (peak command 5.6 N m even with
# the 0.45 N m clamp; sync off converges but commands 4.3 N m, ten times the Touch's limit);
# read as mN m (what HD_CURRENT_JOINT_TORQUE takes), both diverge (gravity is not held).
# Their local loop has a damping ratio of ~0.06 once scaled to the Touch's torque range, and
# the 0.1 s delayed coupling destabilizes it. The gains below keep the thesis's alpha and
# structure, raise k1 for filter damping (derivative gain ~ gamma (k1+1)^2 / (k1+1+alpha)),
# and scale the torque gains to the device: peak command 0.30 N m < 0.45 N m.
gains:
  k1: [10, 10]
  k2: [3, 3]
  k3: [0.4, 0.4]
  k4: [0.03, 0.03]
  gamma: [0.04, 0.04]
  gamma_theta: [0.07, 0.001, 0.001, 0.001]   # Gamma_1: the thesis's [70 1 1 1] x 1e-3
  gamma_b: [0.2, 0.2]                        # Gamma_2

# Simulated Touch devices (devices/sim.py) integrating the touch2 model with its documented
# default parameters (elsync_rt/models/touch2.py). Joint torque limit: the Touch's nominal peak
# force 3.3 N at the l1 = 0.135 m link, 0.45 N m; device and simulator clamp to it.
device: {type: sim, mode: joint, torque_limit: [0.45, 0.45]}

agents:
  - {id: 1, q0: [20, 30], address: "127.0.0.1:47001"}
  - {id: 2, q0: [-15, 5], address: "127.0.0.1:47002"}
  - {id: 3, q0: [5, 45],  address: "127.0.0.1:47003"}

links:
  - {from: 2, to: 1, delay: {mean: 0.100, amp: 0.05, freq: 0.2}}
  - {from: 3, to: 2, delay: {mean: 0.080, amp: 0.02, freq: 0.5}}
  - {from: 1, to: 3, delay: {mean: 0.095, amp: 0.03, freq: 0.25}}

disturbances:
  - {agent: 2, axis: 2, start: 15.0, stop: 17.0, amplitude: 0.1}
