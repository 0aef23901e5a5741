"""The optimisers of the two networks, chosen by name, and what each one's step is worth.

``radam`` is the paper's (Table 1). Its rectification scales every early step down (about 0.2 at
step 100, 0.65 at 1,000 and 0.83 at 2,000 with beta2 = 0.999), which on a CPU budget of a few
thousand iterations is most of a run; ``adam`` with betas (0.9, 0.95) is what SuperTrack's
descendants use. ``muon`` orthogonalises the updates of the hidden matrices (torch.optim.Muon,
learning rate matched to AdamW's RMS) and keeps Adam for the first and last layers and the biases;
its Newton-Schulz iteration runs in float32 on a CPU (see :class:`Muon`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

OPTIMIZERS = ("adam", "radam", "muon")


def newton_schulz(update: torch.Tensor, coefficients: tuple[float, float, float], steps: int, eps: float,
                  dtype: torch.dtype) -> torch.Tensor:
    """torch.optim.Muon's quintic Newton-Schulz orthogonalisation of a matrix ``[A, B]``, in ``dtype``."""
    a, b, c = coefficients
    x = update.to(dtype)
    tall = update.size(0) > update.size(1)
    if tall:
        x = x.T
    x = x / x.norm().clamp(min=eps)  # spectral norm at most 1
    for _ in range(steps):
        gram = x @ x.T
        x = torch.addmm(x, torch.addmm(gram, gram, gram, beta=b, alpha=c), x, beta=a)
    return x.T if tall else x


class Muon(torch.optim.Muon):
    """torch.optim.Muon (same settings, state and update) with its Newton-Schulz iteration in float32
    on a CPU and in bfloat16, as torch's, on a GPU.

    torch's always runs it in bfloat16. A CPU without bfloat16 matrix instructions (AMD Zen 3, for one)
    emulates those products: there each 256 x 256 one took ~10 ms against ~0.3 ms in float32, and the
    ``cpu`` preset's iterations fell from ~4 to 0.8 a second, nine tenths of the time in the optimiser.
    """

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            params, grads, bufs = [], [], []
            self._init_group(group, params, grads, bufs)
            lr, momentum = float(group["lr"]), group["momentum"]
            for param, grad, buf in zip(params, grads, bufs, strict=True):
                buf.lerp_(grad, 1 - momentum)
                update = grad.lerp(buf, momentum) if group["nesterov"] else buf
                dtype = torch.bfloat16 if param.is_cuda else torch.float32
                update = newton_schulz(update, group["ns_coefficients"], group["ns_steps"], group["eps"], dtype)
                param.mul_(1 - lr * group["weight_decay"])
                param.add_(update, alpha=-lr * _muon_lr_ratio(group["adjust_lr_fn"], param.shape))
        return loss


def _muon_lr_ratio(adjust_lr_fn: str | None, shape: torch.Size) -> float:
    """torch.optim.Muon's learning-rate scale of a matrix ``[A, B]``."""
    rows, cols = shape[:2]
    if adjust_lr_fn == "match_rms_adamw":
        return 0.2 * math.sqrt(max(rows, cols))
    return math.sqrt(max(1, rows / cols))  # "original"


class Optimizers:
    """Several torch optimisers driven as one (``zero_grad``, ``step``, state dicts)."""

    def __init__(self, parts: list[torch.optim.Optimizer]):
        self.parts = parts

    @property
    def param_groups(self) -> list[dict]:
        return [g for opt in self.parts for g in opt.param_groups]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for opt in self.parts:
            opt.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        for opt in self.parts:
            opt.step()

    def state_dict(self) -> dict:
        return {"parts": [opt.state_dict() for opt in self.parts]}

    def load_state_dict(self, state: dict) -> None:
        if "parts" not in state and len(self.parts) == 1 and "param_groups" in state:
            state = {"parts": [state]}  # one torch optimiser's state (checkpoints before named optimisers)
        if "parts" not in state or len(state["parts"]) != len(self.parts):
            raise ValueError("the checkpoint's optimiser state is of another optimiser")
        for opt, st in zip(self.parts, state["parts"], strict=True):
            opt.load_state_dict(st)

    def set_lr(self, lr: float) -> None:
        """Set every group's learning rate."""
        for g in self.param_groups:
            g["lr"] = lr


def make_optimizer(net: nn.Sequential, name: str, lr: float, betas: tuple[float, float]) -> Optimizers:
    """The optimiser ``name`` (one of :data:`OPTIMIZERS`) over ``net``'s trainable parameters (frozen
    ones, ``requires_grad`` false, are left out; Muon with every hidden matrix frozen is Adam alone)."""
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {name!r}; known: {list(OPTIMIZERS)}")
    params = [p for p in net.parameters() if p.requires_grad]
    if name == "radam":
        parts = [torch.optim.RAdam(params, lr=lr, betas=betas)]
    elif name == "adam":
        parts = [torch.optim.Adam(params, lr=lr, betas=betas)]
    else:
        linears = [m for m in net if isinstance(m, nn.Linear)]
        if len(linears) < 3:
            raise ValueError("muon needs at least two hidden layers (it optimises the hidden matrices)")
        hidden = [m.weight for m in linears[1:-1] if m.weight.requires_grad]
        ids = {id(p) for p in hidden}
        rest = [p for p in params if id(p) not in ids]
        parts = [Muon(hidden, lr=lr, weight_decay=0.0, adjust_lr_fn="match_rms_adamw")] if hidden else []
        parts.append(torch.optim.Adam(rest, lr=lr, betas=betas))
    return Optimizers(parts)


def step_factor(opt: Optimizers) -> float:
    """What the next update of the first (Adam-family) part is worth against Adam's full step.

    Adam's bias correction makes its steps full size from the first one: 1. RAdam multiplies by its
    rectification ``r_t`` (torch's formula) once ``rho_t > 5``, and before that takes un-adapted
    momentum steps, reported as 0. Muon's orthogonalised steps are full size: 1.
    """
    adam = next((o for o in opt.parts if isinstance(o, torch.optim.Adam | torch.optim.RAdam)), None)
    if not isinstance(adam, torch.optim.RAdam):
        return 1.0
    beta2 = adam.param_groups[0]["betas"][1]
    states = [s for s in adam.state.values() if "step" in s]
    t = float(states[0]["step"]) + 1 if states else 1.0
    return radam_rectification(t, beta2)


def radam_rectification(t: float, beta2: float) -> float:
    """RAdam's ``r_t`` at step ``t`` (1-based), 0 while ``rho_t <= 5`` (the un-adapted steps)."""
    rho_inf = 2 / (1 - beta2) - 1
    rho_t = rho_inf - 2 * t * beta2**t / (1 - beta2**t)
    if rho_t <= 5:
        return 0.0
    return math.sqrt((rho_t - 4) * (rho_t - 2) * rho_inf / ((rho_inf - 4) * (rho_inf - 2) * rho_t))
