"""`TrainLoop`, the loop every trainer shares: step counting, the update, schedules, bf16, resume."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.optim.lr_scheduler import LambdaLR

from wpe.train_loop import TrainLoop


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Linear(3, 1)


def _loss(net: nn.Module) -> torch.Tensor:
    return net(torch.ones(4, 3)).float().pow(2).mean()


def test_steps_are_counted_and_due_every_n_and_at_the_last():
    net = _net()
    seen, due = [], []
    with TrainLoop(net, 5, lr=0.1, weight_decay=0.0, progress=False) as loop:
        while not loop.done:
            seen.append(loop.step)  # during a step: its 0-based index
            with loop.forward():
                loss = _loss(net)
            loop.update(loss)
            if loop.due(2):
                due.append(loop.step)  # after the update: its 1-based number
    assert seen == [0, 1, 2, 3, 4] and due == [2, 4, 5] and loop.done


def test_update_is_the_hand_written_one():
    """AdamW, clipping and the schedule as the trainers wrote them by hand, to the bit."""
    a, b = _net(), _net()
    loop = TrainLoop(
        a,
        3,
        lr=0.1,
        weight_decay=0.01,
        betas=(0.9, 0.99),
        grad_clip=0.5,
        progress=False,
        schedule=lambda opt: LambdaLR(opt, lambda s: 1 / (1 + s)),
    )
    opt = torch.optim.AdamW(b.parameters(), lr=0.1, weight_decay=0.01, betas=(0.9, 0.99))
    sched = LambdaLR(opt, lambda s: 1 / (1 + s))
    for _ in range(3):
        with loop.forward():
            norm_a = loop.update(_loss(a))
        opt.zero_grad(set_to_none=True)
        _loss(b).backward()
        norm_b = nn.utils.clip_grad_norm_(b.parameters(), 0.5)
        opt.step()
        sched.step()
        assert torch.equal(norm_a, norm_b)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert loop.opt.param_groups[0]["lr"] == opt.param_groups[0]["lr"] == 0.1 / 4
    assert str(loop.opt.state_dict()) == str(opt.state_dict())


def test_a_check_that_raises_stops_before_the_update():
    net = _net()
    before = [p.detach().clone() for p in net.parameters()]
    calls = []

    def refuse(loss: torch.Tensor, grad_norm: torch.Tensor | None, step: int) -> None:
        calls.append((loss.item(), grad_norm, step))
        raise RuntimeError("stop")

    loop = TrainLoop(net, 3, lr=0.1, weight_decay=0.0, progress=False)
    with pytest.raises(RuntimeError, match="stop"):
        loop.update(_loss(net), check=refuse)
    assert loop.step == 0 and len(calls) == 1 and calls[0][1:] == (None, 0)  # no clipping: no norm
    assert all(torch.equal(p, q) for p, q in zip(net.parameters(), before, strict=True))


def test_forward_trains_under_bf16_autocast_on_the_models_device():
    net = _net().eval()
    loop = TrainLoop(net, 1, lr=0.1, weight_decay=0.0, bf16=True, progress=False)
    with loop.forward():
        out = net(torch.ones(2, 3))
    assert net.training and out.dtype == torch.bfloat16
    with TrainLoop(net, 1, lr=0.1, weight_decay=0.0, progress=False).forward():
        assert net(torch.ones(2, 3)).dtype == torch.float32


def test_resume_continues_the_optimiser_and_the_count():
    a, b = _net(), _net()
    straight = TrainLoop(a, 4, lr=0.1, weight_decay=0.0, progress=False)
    first = TrainLoop(b, 4, lr=0.1, weight_decay=0.0, progress=False)
    for _ in range(2):
        straight.update(_loss(a))
        first.update(_loss(b))
    resumed = TrainLoop(b, 4, lr=0.1, weight_decay=0.0, progress=False)
    resumed.resume(first.step, first.opt.state_dict())
    with resumed:
        assert resumed.bar.n == 2
        while not resumed.done:
            resumed.update(_loss(b))
    while not straight.done:
        straight.update(_loss(a))
    assert resumed.step == 4
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
