"""The PPO baseline's reward (paper §5.1): ``r = w_rew exp(-sum_k w_k L_k)`` per character and frame.

The ``L_k`` are the six local terms of Algorithm 2 (``lpos, lvel, lrot, lang, hei, up``), each an
L1 mean over bodies and components, computed for one frame between the simulated state ``S_{t+1}``
and the reference ``K_{t+1}``; ``w_rew = 1 / sqrt(0.05 / (1 - gamma))``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from supertrack.learn.features import local
from supertrack.learn.losses import POLICY_TERMS
from supertrack.state import BodyState


def reward_scale(gamma: float) -> float:
    """``w_rew = 1 / sqrt(0.05 / (1 - gamma))`` (0.447 for gamma 0.99)."""
    return 1.0 / math.sqrt(0.05 / (1.0 - gamma))


def tracking_terms(sim: BodyState, kin: BodyState) -> dict[str, Tensor]:
    """The six local terms of one frame, one value per character: ``[N, B] -> {term: [N]}``."""
    p, k = local(sim), local(kin)
    return {
        "lpos": (p.pos_l - k.pos_l).abs().mean((-1, -2)),
        "lvel": (p.vel_l - k.vel_l).abs().mean((-1, -2)),
        "lrot": (p.rot_l - k.rot_l).abs().mean((-1, -2)),
        "lang": (p.ang_l - k.ang_l).abs().mean((-1, -2)),
        "hei": (p.height - k.height).abs().mean(-1),
        "up": (p.up_l - k.up_l).abs().mean(-1),
    }


def calibrate_weights(terms: dict[str, Tensor]) -> dict[str, float]:
    """Weights that give each term an equal share of a sum of 1 on these samples:
    ``w_k = 1 / (6 mean(L_k))``, so a character tracking as well as these samples did earns
    ``w_rew exp(-1)`` a frame, and a perfect one ``w_rew``."""
    n = len(POLICY_TERMS)
    return {k: 1.0 / (n * max(float(terms[k].mean()), 1e-6)) for k in POLICY_TERMS}


def reward(terms: dict[str, Tensor], weights: dict[str, float], w_rew: float) -> Tensor:
    """``[N]`` rewards; a character whose state is not finite earns 0."""
    total = sum(weights[k] * terms[k] for k in POLICY_TERMS)
    return torch.nan_to_num(w_rew * torch.exp(-total), nan=0.0)
