# Thesis section 4.7: the robust law (4.13)-(4.15) in task space (4.7) on three Touch devices,
# first three joints (model touch3, elbow angle absolute as OpenHaptics reports it), ring of
# Fig. 3.11 with the delays (3.42).
name: ch4-exp
law: robust_task
model: touch3
dt: 0.001            # the experiments' 1 kHz servo rate (sec. 2.2)
duration: 30.0       # not stated in the thesis; our choice (docs/thesis.md)
integration: {method: heun, substeps: 1}
alpha: 100
sync: true
units: {angle: rad, length: mm}   # the desired trajectory below is in mm, as (4.39)

# (4.39): x_d = [40 cos(0.1 pi t), -20 - 30 sin(0.2 pi t), -20] mm, in the Touch's device frame
# (OpenHaptics: x to the user's right, y up, z toward the user; origin per
# elsync_rt/models/touch3.py, the workspace-centre posture). The thesis gives x_d in that frame,
# so its numbers are used as printed: a figure eight in the frontal (x, y) plane, starting on
# the user's right, 20 mm behind the origin (away from the user). touch3's z sign was corrected
# (its arm reached away from the user before; the vendor frame and both ROS drivers' URDF say
# toward): the same numbers now lie 40 mm closer to the base than before (reach 0.12 m instead
# of 0.16 m), nearer where the thesis's device had them (about 0.137 m with Carrot404's
# approximate device origin). They stay reachable inside the joint ranges (elbow range on
# q3 - q2): along the path the tightest margin is 0.16 rad, the elbow above its -0.81 rad stop
# (waist and shoulder keep 0.57 rad), cond(J) <= 2.0 (tests/test_models.py). Flipping the sign
# of z instead would have kept the old postures but not the thesis's -20 mm.
desired:
  - {offset: 0.0,   terms: [{amp: 40.0,  freq: 0.3141592653589793, wave: cos}]}
  - {offset: -20.0, terms: [{amp: -30.0, freq: 0.6283185307179586}]}
  - -20.0

# The thesis's gains are k1=[4 4 4] k2=[7 6 6] kf=[500]*3 k3=[190]*3 k4=[0.5 0.5 0.1]
# gamma=[20]*3 beta=[100]*3 Gamma=[100]*3 alpha=100. On the documented touch3 model (tip
# inertia ~0.06 kg, gravity ~0.6 N at the tip) they do NOT work within the Touch's limits under
# either unit convention (`python tools/bench/tune_exp_gains.py configs/ch4_exp.yaml --thesis`, limits
# below applied): in N and m the delayed coupling k3 = 190 N/m destabilizes the network with sync
# on (max |e| 360 mm over the last 5 s, force 194 N against the 3.3 N peak); sync off converges
# (0.40 mm) but asks 14.6 N, a sustained 5.8 N and J'F up to 0.54 / 0.68 / 0.59 N m (2-3x the
# joint limits). In N and mm (the linear gains acting on errors 1000x larger) forces reach
# 8800-15800 N and the error stalls at 26 mm. Scaling the torque gains (gamma, beta, Gamma, k3,
# k4) down by 10-1000x does not help: the local loop loses its damping. The gains below come
# from a random search (tools/bench/tune_exp_gains.py --search) under three constraints: the error
# settles within 3 mm, the commands stay within the device limits, and sync shrinks the early
# spread. Lengths in m, forces in N.
#
# Limits (devices/touchspec.py, vendor material): the force per axis at most the peak 3.3 N; the
# joint torques J'F at most the per-joint clamp 0.200 / 0.350 / 0.200 N m (the vendor's
# CommandJointTorque example's, not a device rating); the SUSTAINED force -- the larger of the 1 s moving RMS of |F| and
# the 1 s exponential RMS (the Touch driver's limiter), touchspec.sustained_force_n -- at most
# the continuous 0.88 N. Holding the arm against gravity alone takes 0.46-0.69 N along the path
# (0.59 N RMS), so the sustained margin is the tight one.
# Evidence in the corrected frame (tools/bench/tune_exp_gains.py configs/ch4_exp.yaml; 30 s,
# simulator, commands before any clamp, so no clamp ever acts); the gains did not need to change:
#   sync on : max |e| last 5 s 1.88 mm (RMS 1.29; 1st s 62 mm), peak J'F 0.098 / 0.127 / 0.060 N m
#             (49 / 36 / 30 % of the limits), peak |F| 1.05 N (32 % of 3.3 N), sustained |F|
#             0.73 N (83 % of 0.88 N), joint-range margin >= 0.168 rad throughout;
#   sync off: max |e| last 5 s 1.82 mm, peak J'F 0.089 / 0.144 / 0.062 N m (44 / 41 / 31 %),
#             peak |F| 1.21 N (37 %), sustained |F| 0.75 N (85 %), margin >= 0.168 rad;
#   early spread (mean range over the first 10 s) 2.63 mm on vs 2.83 mm off: 7 % smaller.
#   Per agent (2026-12-23, the same tool), the sustained equivalent tip force of the joint torques,
#   J^-T (J'F) by touchspec.equivalent_tip_force (the Touch driver's damped inverse, which its
#   joint mode limits; here F again, sigma_min(J) >= 85 mm): sync on 0.701 / 0.730 / 0.698 N
#   (agents 1 / 2 / 3), sync off 0.739 / 0.751 / 0.752 N, as the sustained |F| above; adding the
#   disturbance to the command, as a live Touch run does, changes none of them (agent 2's window
#   peaks at 0.721 / 0.747 N).
# Per-axis random searches (--search 200 --seed 4 --per-joint --use 0.9) found larger relative
# reductions only by slowing the sync-off run (e.g. 42 % with a 3.2 mm spread on, worse than
# 2.63 mm here), so the uniform gains stay. `elsync check-gains`: Theorem 4.2's sufficient
# conditions are not met (lambda_min(k3) 1.6 vs 2477-4413; the k5 condition fails), as before and as
# for the thesis's own gains: convergence rests on the simulated evidence above.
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
# experiment. force_limit: the Touch's nominal peak force 3.3 N per axis (the device clamps the
# force); torque_limit: the per-joint clamp (the vendor example's), which the simulator applies to J'F
# (devices/sim.py's simulated device clamps the force only; the gains above reach neither).
device: {type: sim, mode: cartesian, force_limit: [3.3, 3.3, 3.3], torque_limit: [0.200, 0.350, 0.200]}

# Initial joint angles are not given; postures near the workspace centre (0, 1.03, 0.55) rad.
agents:
  - {id: 1, q0: [0.10, 0.90, 0.50], address: "127.0.0.1:47011"}
  - {id: 2, q0: [-0.15, 1.10, 0.65], address: "127.0.0.1:47012"}
  - {id: 3, q0: [0.05, 0.95, 0.40], address: "127.0.0.1:47013"}

links:
  - {from: 2, to: 1, delay: {mean: 0.100, amp: 0.05, freq: 0.2}}
  - {from: 3, to: 2, delay: {mean: 0.080, amp: 0.02, freq: 0.5}}
  - {from: 1, to: 3, delay: {mean: 0.095, amp: 0.03, freq: 0.25}}

# Figure-only in the thesis: a 0.5 N rectangular pulse on robot 2, y axis, t in [20, 22) s (docs/thesis.md).
disturbances:
  - {agent: 2, axis: y, start: 20.0, stop: 22.0, amplitude: 0.5}
