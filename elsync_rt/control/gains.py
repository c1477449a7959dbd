"""Packed gain layout shared by all laws (rows of a (N_GAIN_ROWS, n_e) array).

Thesis symbols -> config keys -> rows:
  k1 -> K1, k2 -> K2, k_f -> KF, gamma -> GAMMA, beta -> BETA,
  Gamma_2 (ch.3 disturbance adaptation) and Gamma (ch.4 disturbance) -> GAMMA_B,
  Gamma (ch.5 robustness term ||Y||^2) -> GAMMA_Y.
Gamma_1 (ch.3 parameter adaptation) has the parameter dimension and is passed
separately. Rows a law does not use are ignored by it.
"""
K1 = 0
K2 = 1
KF = 2
GAMMA = 3
BETA = 4
GAMMA_B = 5
GAMMA_Y = 6
N_GAIN_ROWS = 7

ROW_OF_KEY = {
    "k1": K1,
    "k2": K2,
    "kf": KF,
    "gamma": GAMMA,
    "beta": BETA,
    "gamma_b": GAMMA_B,
    "gamma_y": GAMMA_Y,
}
