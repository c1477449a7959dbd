# Thesis section 3.7: the adaptive law (3.12)-(3.13) on three Touch devices, first two joints
# (model touch2, (3.39)-(3.40) with the cos^2 fix of docs/thesis.md), ring of Fig. 3.11, delays (3.42).
name: ch3-exp
law: adaptive
model: touch2
dt: 0.001            # the experiments' 1 kHz servo rate (sec. 2.2)
duration: 30.0       # not stated in the thesis; our choice (docs/thesis.md)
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
# gravity 0.1 N m, almost no friction) they do NOT work within the Touch's limits under either
# unit convention (`python tools/bench/tune_exp_gains.py configs/ch3_exp.yaml --thesis`): read as N m,
# they command 3.9 / 6.1 N m (waist / shoulder) with sync on and 2.1 / 4.3 N m with sync off,
# 10-20x the per-joint clamp below; with sync on the clamped shoulder still chatters at the
# limit in 12 % of the last 5 s (0.62 N m asked) and the error stalls at 1.2 deg. Read as mN m
# (what HD_CURRENT_JOINT_TORQUE takes) both diverge (gravity is not held).
# Their local loop has a damping ratio of ~0.06 once scaled to the Touch's torque range, and
# the 0.1 s delayed coupling destabilizes it. The gains below keep the thesis's alpha and
# structure, raise k1 for filter damping (derivative gain ~ gamma (k1+1)^2 / (k1+1+alpha)),
# and scale the torque gains to the device.
#
# Limits: the per-joint torque clamp, 0.200 (waist) and 0.350 (shoulder) N m
# (devices/touchspec.py TOUCH_EXAMPLE_TORQUE_CLAMP_NM: the clamp of OpenHaptics' CommandJointTorque
# example, not a device rating), and the Touch's one continuous rating, 0.88 N at the tip, which
# the Touch driver applies in joint mode to the equivalent tip force J(q)^-T tau (its sustained
# value, touchspec.sustained_force_n: the larger of the 1 s moving and exponential RMS).
# The largest command of a run is the sync term at t = 0, k3 times the agents'
# initial error differences (35 deg on the waist, 40 deg on the shoulder between neighbours),
# so k3 is set per joint from it: k3 = [0.2, 0.4] (was 0.4 on both, which asked 0.288 N m of
# the waist). k4 stays 0.03: the delayed e_f coupling destabilizes the shoulder from ~0.12 on.
# Evidence (tools/bench/tune_exp_gains.py configs/ch3_exp.yaml; 30 s, simulator, commands before
# any clamp, so no clamp ever acts):
#   sync on : max |e| last 5 s 0.725 deg (1st s 31.1 deg), peak |tau| 0.167 / 0.299 N m
#             = 83 % / 85 % of the limits (33 / 51 mN m to spare), both at t <= 2 ms;
#   sync off: max |e| last 5 s 0.438 deg, peak |tau| 0.046 / 0.112 N m (23 % / 32 %);
#   early spread (mean range over the first 10 s) 3.33 deg on vs 3.61 deg off: 8 % smaller.
#   Sustained equivalent tip force of each agent's joint torques (2026-12-23, the same tool:
#   J^-T tau by touchspec.equivalent_tip_force, the driver's damped inverse, sigma_min(J) >= 73 mm;
#   touch2 has no elbow angle: the uncommanded elbow hangs, q3 = max(0, q2 - 0.81) rad):
#   sync on 0.822 / 0.774 / 0.802 N (agents 1 / 2 / 3; 93 % of 0.88 N), sync off 0.762 /
#   0.755 / 0.767 N (87 %), so the limiter would not act; adding the disturbance to the command,
#   as a live Touch run does, moves only agent 2's without sync, to 0.759 N. Holding the arm
#   against gravity alone takes 0.736 N (g1 / l1, whatever q2) and no gain changes that: the
#   margin rests on the hanging elbow (with the elbow held at +0.5 rad instead the largest is
#   0.876 N, at -0.3 rad 0.951 N: there the limiter would act).
# A random search over k1, k2, gamma, Gamma_2 (--search 250 --seed 3 --per-joint --factor 2.5
# --use 0.9, with k3 = [0.22, 0.42], k4 = [0.03, 0.1]) found at best 10 % (at 86 % of the
# limits) by changing all four per joint; the t = 0 sync term binds, so the simpler set here.
# `elsync check-gains`: Theorem 3.1's sufficient conditions are not met (lambda_min(k3) 0.2 vs
# 2477-4413 per link; the k5 condition fails), as for the thesis's own gains and
# the previous set: convergence rests on the simulated evidence above.
gains:
  k1: [10, 10]
  k2: [3, 3]
  k3: [0.2, 0.4]
  k4: [0.03, 0.03]
  gamma: [0.04, 0.04]
  gamma_theta: [0.07, 0.001, 0.001, 0.001]   # Gamma_1: the thesis's [70 1 1 1] x 1e-3
  gamma_b: [0.2, 0.2]                        # Gamma_2

# Simulated Touch devices (devices/sim.py) integrating the touch2 model with its documented
# default parameters (elsync_rt/models/touch2.py). Joint torque limits: the per-joint clamp of the
# vendor's CommandJointTorque example for waist and shoulder (0.200, 0.350 N m; devices/touchspec.py),
# not a rating; device and simulator
# clamp to them (the gains above never reach them).
device: {type: sim, mode: joint, torque_limit: [0.200, 0.350]}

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
