"""Every registered descriptor's raw value, written again in numpy from a recorded unit trace
(qmix_rl.rollout.UnitTrace) and the formulas in qd_core.descriptors' docstring, so that the
rollout's in-scan sums are checked against code that shares nothing with them."""

from __future__ import annotations

import numpy as np

EARLY_STEPS = 30  # the docstring's opening of a battle
FLANK_DEPTH, FLANK_MAX_UNITS, TANK_LEAD = 1.0, 2, 2.0


def _centroid(pos: np.ndarray, mask: np.ndarray) -> np.ndarray:
    w = mask.astype(float)
    return (w @ pos) / max(w.sum(), 1.0)


def raw_values(trace, n_allies: int, melee_types: np.ndarray) -> dict[str, float]:
    """{descriptor name: pooled raw value} over every env of `trace` (time-major)."""
    pos, alive, health = (np.asarray(x, float) for x in (trace.positions, trace.alive,
                                                          trace.health))
    alive = alive.astype(bool)
    actions, active = np.asarray(trace.actions), np.asarray(trace.active).astype(bool)
    types = np.asarray(trace.unit_types)
    steps, envs = active.shape
    sums = {k: [0.0, 0.0] for k in ("movement_share", "ally_spread", "melee_depth",
                                     "front_lead", "front_damage_share", "melee_flank",
                                     "lead_damage_share")}
    for e in range(envs):
        start = pos[0, e]
        axis = (_centroid(start[n_allies:], alive[0, e, n_allies:])
                - _centroid(start[:n_allies], alive[0, e, :n_allies]))
        axis /= max(np.linalg.norm(axis), 1e-6)
        melee = melee_types[types[e, :n_allies]]
        for t in range(steps):
            if not active[t, e]:
                continue
            a = alive[t, e, :n_allies]
            p = pos[t, e, :n_allies]
            act = actions[t, e]
            moves = np.sum(a & (act < 4))
            sums["movement_share"][0] += moves
            sums["movement_share"][1] += moves + np.sum(a & (act >= 5))
            idx = np.flatnonzero(a)
            if len(idx) >= 2:
                d = [np.linalg.norm(p[i] - p[j]) for i in idx for j in idx if i != j]
                sums["ally_spread"][0] += np.mean(d)
                sums["ally_spread"][1] += 1
            enemies = alive[t, e, n_allies:]
            centre = _centroid(pos[t, e, n_allies:], enemies)
            if np.any(a & melee) and np.any(enemies):
                sums["melee_depth"][0] += max((p[i] - centre) @ axis for i in idx if melee[i])
                sums["melee_depth"][1] += 1
            if len(idx) == 0:
                continue
            if np.any(enemies):
                behind = [i for i in idx if (p[i] - centre) @ axis >= FLANK_DEPTH]
                flank = any(melee[i] for i in behind) and len(behind) <= FLANK_MAX_UNITS
                sums["melee_flank"][0] += flank
                sums["melee_flank"][1] += 1
            along = p @ axis
            front = idx[np.argmax(along[idx])]
            if t < EARLY_STEPS and len(idx) >= 2:
                sums["front_lead"][0] += along[front] - np.mean([along[i] for i in idx
                                                                 if i != front])
                sums["front_lead"][1] += 1
            # Health after the step: the next step's, or the frozen terminal state's.
            after = health[min(t + 1, steps - 1), e, :n_allies]
            damage = np.where(a, np.maximum(health[t, e, :n_allies] - after, 0.0), 0.0)
            sums["front_damage_share"][0] += damage[front]
            sums["front_damage_share"][1] += damage.sum()
            if t < EARLY_STEPS:
                lead = [i for i in idx if len(idx) >= 2 and along[i] - np.mean(
                    [along[j] for j in idx if j != i]) >= TANK_LEAD]
                sums["lead_damage_share"][0] += sum(damage[i] for i in lead)
                sums["lead_damage_share"][1] += damage.sum()
    return {k: (num / den if den > 0 else None) for k, (num, den) in sums.items()}
