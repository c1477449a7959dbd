# How conservative is Theorem 3.1's sufficient condition on k3?
#
#   elsync sweep configs/sweeps/ch3_k3_delay.yaml --out docs/sweeps/ch3_k3_delay
#
# ch3_sim (five planar arms, adaptive law (3.12)) with every link's delay T_ij(t) =
# 0.5 + d sin(t): d is then both the amplitude (s) and the rate bound d_ij = sup |dT/dt|
# of the theorem. The grid: the sync gain k3 (every axis of every link) against d. The
# theorem asks lambda_min(k3) > 1 + (1-d)/4 + (1-d)/(4 d^2) + 1/(4(1-d)) on every link;
# check-gains decides it per cell and the map (map.png, extra 'plot') draws its boundary
# over the measured synchronization error and divergence.
config: ../ch3_sim.yaml
fixed:
  - links[*].delay.mean=0.5
  - links[*].delay.freq=1.0
set:
  - gains.k3=2:500:9:log
  - links[*].delay.amp=0.02:0.42:6
duration: 20
