"""Tests of the optimisers by name: RAdam's rectification against worked values, what each step is
worth, Muon on the hidden matrices only, state round trips and a clear error for unknown names."""

from __future__ import annotations

import pytest
import torch

from supertrack.learn.networks import NetConfig, mlp
from supertrack.learn.optim import make_optimizer, radam_rectification, step_factor


def test_radam_rectification_damps_the_first_thousands_of_steps():
    """With beta2 = 0.999, r_t is about 0.21 at step 100, 0.65 at 1,000 and 0.83 at 2,000 (torch's formula),
    0 while rho_t <= 5 (the first few steps), and tends to 1; with beta2 = 0.95 it is past 0.9 by step 200."""
    assert radam_rectification(3, 0.999) == 0.0
    assert radam_rectification(100, 0.999) == pytest.approx(0.21, abs=0.01)
    assert radam_rectification(1000, 0.999) == pytest.approx(0.65, abs=0.01)
    assert radam_rectification(2000, 0.999) == pytest.approx(0.83, abs=0.01)
    assert radam_rectification(100_000, 0.999) == pytest.approx(1.0, abs=1e-3)
    assert radam_rectification(200, 0.95) > 0.9


def _train_steps(opt, net, steps: int) -> None:
    for _ in range(steps):
        opt.zero_grad()
        net(torch.randn(8, 4)).pow(2).mean().backward()
        opt.step()


def test_step_factor_is_one_for_adam_and_the_rectification_for_radam():
    torch.manual_seed(0)
    net = mlp(4, 2, NetConfig(2, 8))
    adam = make_optimizer(net, "adam", 1e-3, (0.9, 0.95))
    _train_steps(adam, net, 3)
    assert step_factor(adam) == 1.0
    radam = make_optimizer(net, "radam", 1e-3, (0.9, 0.999))
    assert step_factor(radam) == 0.0  # before any step: step 1 is un-adapted
    _train_steps(radam, net, 99)
    assert step_factor(radam) == pytest.approx(radam_rectification(100, 0.999))
    assert isinstance(radam.parts[0], torch.optim.RAdam)


def test_muon_takes_the_hidden_matrices_and_adam_the_rest():
    net = mlp(4, 2, NetConfig(3, 8))  # linears: in, 2 hidden, out
    opt = make_optimizer(net, "muon", 1e-3, (0.9, 0.95))
    muon, adam = opt.parts
    assert isinstance(muon, torch.optim.Muon) and isinstance(adam, torch.optim.Adam)
    hidden = {id(net[2].weight), id(net[4].weight)}
    assert {id(p) for g in muon.param_groups for p in g["params"]} == hidden
    others = {id(p) for g in adam.param_groups for p in g["params"]}
    assert others.isdisjoint(hidden) and len(others) == len(list(net.parameters())) - 2
    before = [p.detach().clone() for p in net.parameters()]
    _train_steps(opt, net, 2)
    assert all(not torch.equal(a, p) for a, p in zip(before, net.parameters(), strict=True))
    assert step_factor(opt) == 1.0


@pytest.mark.parametrize("adjust_lr_fn", ["match_rms_adamw", "original"])
def test_muon_is_torchs_update_with_its_iteration_in_float32(monkeypatch: pytest.MonkeyPatch, adjust_lr_fn: str):
    """With the Newton-Schulz iteration in bfloat16, our Muon's steps (momentum, Nesterov, learning-rate scale)
    are torch.optim.Muon's to the bit; in float32 (what it runs on a CPU) they are within bfloat16's rounding of
    torch's, on a tall and a wide matrix."""
    from supertrack.learn import optim

    torch.manual_seed(0)
    weights = [torch.randn(12, 5), torch.randn(5, 12)]

    def run(cls) -> list[torch.Tensor]:
        ps = [torch.nn.Parameter(w.clone()) for w in weights]
        opt = cls(ps, lr=0.02, weight_decay=0.01, adjust_lr_fn=adjust_lr_fn)
        gen = torch.Generator().manual_seed(1)
        for _ in range(3):
            for q in ps:
                q.grad = torch.randn(q.shape, generator=gen)
            opt.step()
        return [q.detach() for q in ps]

    theirs = run(torch.optim.Muon)
    ours = run(optim.Muon)
    for a, b in zip(ours, theirs, strict=True):
        assert torch.allclose(a, b, atol=2e-3) and not torch.equal(a, b)  # float32 against bfloat16
    torch_ns = optim.newton_schulz
    monkeypatch.setattr(optim, "newton_schulz", lambda u, c, n, e, dtype: torch_ns(u, c, n, e, torch.bfloat16))
    for a, b in zip(run(optim.Muon), theirs, strict=True):
        assert torch.equal(a, b)


def test_state_round_trip_and_learning_rate_scaling():
    torch.manual_seed(0)
    net = mlp(4, 2, NetConfig(3, 8))
    opt = make_optimizer(net, "muon", 1e-3, (0.9, 0.95))
    _train_steps(opt, net, 2)
    again = make_optimizer(net, "muon", 1e-3, (0.9, 0.95))
    again.load_state_dict(opt.state_dict())
    assert again.parts[1].state_dict()["state"].keys() == opt.parts[1].state_dict()["state"].keys()
    again.set_lr(5e-4)
    assert all(g["lr"] == 5e-4 for g in again.param_groups)
    with pytest.raises(ValueError, match="another optimiser"):
        make_optimizer(net, "adam", 1e-3, (0.9, 0.95)).load_state_dict(opt.state_dict())


def test_a_single_optimiser_loads_a_plain_torch_state():
    """Checkpoints written before optimisers had names hold one torch optimiser's state dict."""
    net = mlp(4, 2, NetConfig(2, 8))
    old = torch.optim.RAdam(net.parameters(), lr=1e-3)
    opt = make_optimizer(net, "radam", 1e-3, (0.9, 0.999))
    _train_steps(old, net, 2)
    opt.load_state_dict(old.state_dict())
    assert int(opt.parts[0].state_dict()["state"][0]["step"]) == 2


def test_unknown_optimizer_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown optimizer 'sgd'"):
        make_optimizer(mlp(4, 2, NetConfig(2, 8)), "sgd", 1e-3, (0.9, 0.95))
    with pytest.raises(ValueError, match="two hidden layers"):
        make_optimizer(mlp(4, 2, NetConfig(1, 8)), "muon", 1e-3, (0.9, 0.95))
