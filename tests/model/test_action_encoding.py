"""The DiT's action encodings: linear, quantisation bins and decimal-digit tokens."""

from dataclasses import asdict, replace

import pytest
import torch

from wpe.model.dit import DIGIT_VOCAB, DiT
from wpe.model.info import count_parameters
from wpe.model.presets import ACTION_ENCODINGS, PAPER, DiTConfig

from ._helpers import TINY, inputs, randomize_zero_init


def _model(encoding: str, **kw) -> DiT:
    torch.manual_seed(0)
    return DiT(replace(TINY, action_encoding=encoding, **kw)).eval()


def _strings(tokens: torch.Tensor) -> list[list[str]]:
    return [["".join(DIGIT_VOCAB[i] for i in s) for s in row] for row in tokens.tolist()]


@pytest.mark.parametrize("encoding", ACTION_ENCODINGS)
def test_each_encoding_conditions_every_frame_on_its_action(encoding):
    model = _model(encoding)
    x, t, a = inputs(TINY, batch=2, frames=5)
    with torch.no_grad():
        c = model.condition(t, a)
        other = model.condition(t, a + 1.0)
        assert model(x, t, a).shape == x.shape
    assert c.shape == (2, 5, TINY.dim)
    assert (c - other).abs().amax(-1).min() > 1e-4  # every frame's conditioning moved


def test_linear_keeps_the_state_dict_keys_and_old_configs_load_as_linear():
    assert [k for k in DiT(TINY).state_dict() if k.startswith("action_embed")] == [
        "action_embed.weight",
        "action_embed.bias",
    ]
    old = {k: v for k, v in asdict(TINY).items() if not k.startswith("action_")} | {"action_dim": TINY.action_dim}
    cfg = DiTConfig(**old)  # a config.json written before action encodings existed
    assert cfg.action_encoding == "linear" and cfg == TINY
    assert isinstance(DiT(cfg).action_embed, torch.nn.Linear)
    DiT(cfg).load_state_dict(DiT(TINY).state_dict())
    assert count_parameters(PAPER) == pytest.approx(609e6, rel=0.02)


def test_bad_encoding_settings_raise():
    with pytest.raises(ValueError, match=r"action_encoding 'text' is not one of \['linear', 'bins', 'digits'\]"):
        DiTConfig(action_encoding="text")
    with pytest.raises(ValueError, match="action_bins must be >= 2"):
        DiTConfig(action_encoding="bins", action_bins=1)
    with pytest.raises(ValueError, match="action_range must be positive"):
        DiTConfig(action_range=0.0)


def test_bins_quantise_each_dim_over_the_clipped_range():
    model = _model("bins", action_bins=6, action_range=3.0)  # bins of width 1 over [-3, 3]
    a = torch.tensor([[-9.0, -2.5, -0.01, 0.0, 0.99, 2.999, 3.0, 7.0]]).T.expand(-1, TINY.action_dim)
    assert model.action_embed.tokens(a)[:, 0].tolist() == [0, 0, 2, 3, 3, 5, 5, 5]
    embed = model.action_embed
    with torch.no_grad():
        same = embed(torch.tensor([[0.1, -1.2, 2.5]])), embed(torch.tensor([[0.9, -1.9, 9.0]]))
        differ = embed(torch.tensor([[1.1, -1.2, 2.5]]))
    torch.testing.assert_close(same[0], same[1], rtol=0, atol=0)
    assert (same[0] - differ).abs().max() > 1e-4


def test_digits_write_each_value_as_a_signed_decimal_string():
    model = _model("digits")  # range 3, 2 decimals: 5 characters
    a = torch.tensor([[1.25, -0.03, 0.526], [0.004, -0.004, 9.0], [-7.0, 2.0, -1.0]])
    assert _strings(model.action_embed.tokens(a)) == [
        ["+1.25", "-0.03", "+0.53"],
        ["+0.00", "+0.00", "+3.00"],
        ["-3.00", "+2.00", "-1.00"],
    ]
    wide = _model("digits", action_range=12.0, action_decimals=1)
    assert _strings(wide.action_embed.tokens(torch.tensor([[-11.96, 0.5, 30.0]]))) == [["-12.0", "+00.5", "+12.0"]]
    g = torch.Generator().manual_seed(0)
    values = torch.rand(200, TINY.action_dim, generator=g) * 5.8 - 2.9
    expect = [[f"{v:+.2f}" for v in row] for row in values.double().tolist()]
    assert _strings(model.action_embed.tokens(values)) == expect

    embed = model.action_embed
    with torch.no_grad():
        same = embed(torch.tensor([[0.521, -0.004, 4.0]])), embed(torch.tensor([[0.519, 0.003, 3.0]]))
        differ = embed(torch.tensor([[0.53, 0.0, 3.0]]))
    torch.testing.assert_close(same[0], same[1], rtol=0, atol=0)
    assert (same[0] - differ).abs().max() > 1e-4


@pytest.mark.parametrize("encoding", ["bins", "digits"])
def test_tables_start_as_dit_embeddings_and_only_looked_up_entries_learn(encoding):
    model = randomize_zero_init(_model(encoding))
    table = model.action_embed.table
    assert 0.015 < table.weight.std() < 0.025  # N(0, 0.02), as DiT's label embedding
    looked_up = []
    table.register_forward_pre_hook(lambda _, args: looked_up.append(args[0].flatten()))
    x, t, a = inputs(TINY, batch=1, frames=3)
    model(x, t, a).pow(2).mean().backward()
    used = torch.zeros(table.num_embeddings, dtype=torch.bool)
    used[torch.cat(looked_up)] = True
    row_grad = table.weight.grad.abs().sum(-1)
    assert (row_grad[used] > 0).all() and (row_grad[~used] == 0).all()
