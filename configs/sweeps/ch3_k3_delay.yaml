# How conservative are Theorem 3.1's sufficient conditions?
#
#   elsync sweep configs/sweeps/ch3_k3_delay.yaml --out docs/sweeps/ch3_k3_delay
#
# ch3_sim (five planar arms, adaptive law (3.12)) with every link's delay T_ij(t) =
# 0.5 + d sin(t): d is then both the amplitude (s) and the rate bound d_ij = sup |dT/dt|
# of the theorem. The grid: the sync gain k3 (every axis of every link) against d.
# check-gains decides three conditions per link: d_ij < 1, lambda_min(k3) > 1 + (1-d)/4 +
# (1-d)/(4 d^2) + 1/(4(1-d)), and k5 (what the alpha equality leaves) > 1 + 1/(4(1-d));
# results.csv has each, per link, as holds/fails, and the map (map.png, extra 'plot')
# draws them over the measured synchronization error and each run's outcome: diverged,
# ran to the end with its last-5-s RMS error above error_bound (deg), or converged.
config: ../ch3_sim.yaml
fixed:
  - links[*].delay.mean=0.5
  - links[*].delay.freq=1.0
set:
  - gains.k3=2:500:9:log
  - links[*].delay.amp=0.02:0.42:6
duration: 20
error_bound: 10
