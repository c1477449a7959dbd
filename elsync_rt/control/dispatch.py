"""The compiled law dispatch: one branch per built-in law, by ``LawSpec.law_id``.

The simulator's loop calls ``law_init`` / ``law_step`` with the law's id;
numba compiles (and caches) one loop that serves every law here. A law
without a branch runs on a copy of the loop compiled for it alone
(``sim.engine``), so a branch is an optimisation (on-disk cache), not a
requirement.
"""
from __future__ import annotations

from numba import njit

from . import ch3_adaptive, ch4_robust, ch5_redundant


@njit(cache=True)
def law_init(law_id, t, y, h, p, s):
    if law_id == 0:
        ch3_adaptive.init(t, y, h, p, s)
    elif law_id == 1:
        ch3_adaptive.init_velocity_form(t, y, h, p, s)
    elif law_id == 2 or law_id == 3:
        ch4_robust.init(t, y, h, p, s)
    elif law_id == 4:
        ch5_redundant.init(t, y, h, p, s)


@njit(cache=True)
def law_step(law_id, t, y, h, peers, p, s, o):
    if law_id == 0:
        ch3_adaptive.step(t, y, h, peers, p, s, o)
    elif law_id == 1:
        ch3_adaptive.step_velocity_form(t, y, h, peers, p, s, o)
    elif law_id == 2:
        ch4_robust.step(t, y, h, peers, p, s, o)
    elif law_id == 3:
        ch4_robust.step_task(t, y, h, peers, p, s, o)
    elif law_id == 4:
        ch5_redundant.step(t, y, h, peers, p, s, o)

