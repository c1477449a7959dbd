"""Gain conditions of Theorems 3.1, 4.2 and 5.1 that the configuration alone decides.

The conditions are sufficient, not necessary (the thesis's own simulation gains
violate some of them). Each is reported as holds / fails / not checkable with
the numbers on both sides. Per link ``j -> i`` with ``d = d_ij``:

- ``d_ij = sup |dT_ij/dt| < 1``;
- ``lambda_min(k3_ij) > 1 + (1-d)/4 + (1-d)/(4 d^2) + 1/(4(1-d))``;
- ``k5_ij > 1 + 1/(4(1-d))`` where ``k5_ij`` is what the alpha equality leaves:
  ``k5 = lambda_min(k4) alpha - lmax(k1j+1)^2 (1-d)/4 - lmax(k2i)^2
  - lmax(k2j)^2 (1-d)/(4 d^2) - lmax(k4)^2 (1-d)/4``.
The equalities for gamma, k2, k_f and the k1/k6..k8 inequalities involve the
model bounds zeta, rho, m1, m2, which a configuration does not give.

``check`` is the one evaluation: ``elsync check-gains`` prints it, and a sweep's
results.csv (``condition_columns``, one ``cond_<kind>[<from>-><to>]`` column
per checkable condition) and its map (``analysis.sweepplot``) tabulate it per
variant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import Scenario
from ..control.gains import K1, K2

#: the per-link conditions: kind -> the statement (its side of the comparison is ``Condition.less``)
LINK_CONDITIONS = {
    "d": "d_ij < 1",
    "k3": "lambda_min(k3) > 1 + (1-d)/4 + (1-d)/(4d^2) + 1/(4(1-d))",
    "k5": "k5 (from the alpha equality) > 1 + 1/(4(1-d))",
}


@dataclass(frozen=True)
class Condition:
    name: str
    status: str  # "holds" | "fails" | "not checkable"
    lhs: str
    rhs: str
    note: str = ""
    less: bool = False  # the condition reads lhs < rhs (else lhs > rhs)
    kind: str = ""  # a key of LINK_CONDITIONS ("" for the conditions that are not checkable)
    link: tuple[int, int] | None = None  # (sender, receiver)
    lhs_value: float = math.nan  # the numbers of lhs and rhs (the strings are rounded for the report)
    rhs_value: float = math.nan

    @property
    def column(self) -> str:
        """Its results.csv column (a sweep's table of the checkable conditions)."""
        return f"cond_{self.kind}[{self.link[0]}->{self.link[1]}]" if self.link is not None else ""


def _link_condition(kind: str, link, holds: bool, lhs: float, rhs: float, lhs_text: str, rhs_text: str,
                    note: str = "") -> Condition:
    return Condition(f"link {link.sender}->{link.receiver}: {LINK_CONDITIONS[kind]}", "holds" if holds else "fails",
                     lhs_text, rhs_text, note, less=kind == "d", kind=kind, link=(link.sender, link.receiver),
                     lhs_value=lhs, rhs_value=rhs)


def _k3_bound(d: float) -> float:
    if d <= 0.0:
        return float("inf")  # the (1-d)/(4 d^2) term: the proof needs a time-varying delay
    return 1 + (1 - d) / 4 + (1 - d) / (4 * d * d) + 1 / (4 * (1 - d))


def check(scen: Scenario) -> list[Condition]:
    spec = scen.spec
    out: list[Condition] = []
    if not spec.link_conditions:
        return out
    by_id = {a.id: a for a in scen.agents}
    for link in scen.links:
        d = link.rate_bound
        out.append(_link_condition("d", link, d < 1, d, 1.0, f"d = {d:.4g}", "1"))
        k3min = float(link.k3.min())
        bound = _k3_bound(d)
        out.append(_link_condition("k3", link, k3min > bound, k3min, bound, f"{k3min:.4g}", f"{bound:.4g}"))
        i, j = by_id[link.receiver], by_id[link.sender]
        if d > 0:
            k5 = (float(link.k4.min()) * scen.alpha
                  - float((j.gains[K1] + 1).max()) ** 2 * (1 - d) / 4
                  - float(i.gains[K2].max()) ** 2
                  - float(j.gains[K2].max()) ** 2 * (1 - d) / (4 * d * d)
                  - float(link.k4.max()) ** 2 * (1 - d) / 4)
            need = 1 + 1 / (4 * (1 - d))
            out.append(_link_condition("k5", link, k5 > need, k5, need, f"k5 = {k5:.4g}", f"{need:.4g}"))
        else:
            out.append(_link_condition("k5", link, False, -math.inf, 1.25, "k5 = -inf", "finite",
                                       "d = 0 makes the alpha equality's 1/d^2 term infinite"))
    for name in spec.unchecked_conditions:
        out.append(Condition(name, "not checkable", "-", "-",
                             "needs the model bounds zeta, rho, m1, m2, which the configuration does not give"))
    return out


def checkable(scen: Scenario) -> list[Condition]:
    """The conditions ``check`` decides (holds or fails) for this scenario."""
    return [c for c in check(scen) if c.status != "not checkable"]


def condition_columns(scen: Scenario) -> dict[str, str]:
    """A sweep variant's results.csv columns: ``holds`` / ``fails`` per checkable condition."""
    return {c.column: c.status for c in checkable(scen)}


def report(scen: Scenario) -> tuple[str, int]:
    """Text report and the number of failing conditions."""
    conds = check(scen)
    if scen.spec.theorem is None or not conds:
        return f"{scen.name}: law {scen.law} states no gain conditions to check", 0
    w = max(len(c.name) for c in conds)
    lines = [f"{scen.name}: gain conditions of {scen.spec.theorem} (sufficient, not necessary)"]
    for c in conds:
        holds_op, fails_op = ("<", ">=") if c.less else (">", "<=")
        cmp = holds_op if c.status == "holds" else fails_op
        nums = f"{c.lhs} {cmp} {c.rhs}" if c.status != "not checkable" else ""
        lines.append(f"  {c.status:<13}  {c.name:<{w}}  {nums}" + (f"  ({c.note})" if c.note else ""))
    fails = sum(c.status == "fails" for c in conds)
    lines.append(f"  {sum(c.status == 'holds' for c in conds)} hold, {fails} fail, "
                 f"{sum(c.status == 'not checkable' for c in conds)} not checkable")
    return "\n".join(lines), fails
