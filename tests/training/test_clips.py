import numpy as np
import pytest
import torch

from wpe.data.actions import ActionNormalizer, frame_actions
from wpe.errors import WpeError
from wpe.training.clips import ClipSampler


def test_frame_actions_concatenates_the_skipped_steps():
    a = np.arange(12, dtype=np.float32).reshape(6, 2)  # step s has action (2s, 2s+1)
    fa = frame_actions(a, 3)
    assert fa.shape == (6, 6)
    # frame 4 was reached by the actions of steps 1, 2, 3
    np.testing.assert_array_equal(fa[4], [2, 3, 4, 5, 6, 7])
    # before the episode starts: zeros
    np.testing.assert_array_equal(fa[1], [0, 0, 0, 0, 0, 1])


def test_normalizer_leaves_constant_dims_centred():
    n = ActionNormalizer.from_stats({"mean": [1.0, 0.0], "std": [2.0, 0.0]})
    np.testing.assert_allclose(n(np.array([[3.0, 0.0]])), [[1.0, 0.0]])


def test_sampler_clips_follow_the_frame_skip():
    t = 20
    latents = [torch.arange(t, dtype=torch.float32).view(t, 1, 1, 1).expand(t, 2, 2, 2).clone()]
    actions = [np.arange(t, dtype=np.float32)[:, None]]
    s = ClipSampler(latents, actions, length=4, frame_skip=3, seed=0)
    x, a = s.sample(16)
    assert x.shape == (16, 4, 2, 2, 2) and a.shape == (16, 4, 3)
    frames = x[:, :, 0, 0, 0]
    assert torch.all(frames[:, 1:] - frames[:, :-1] == 3)
    # the action vector of frame j holds the three steps before it
    np.testing.assert_array_equal(a[:, 1].numpy(), (frames[:, 1:2] - torch.tensor([3.0, 2.0, 1.0])).numpy())


def test_sampler_errors():
    with pytest.raises(WpeError, match="empty"):
        ClipSampler([], [], 4, 1)
    with pytest.raises(WpeError, match="needs 10 dataset frames, the longest episode has 5"):
        ClipSampler([torch.zeros(5, 1, 1, 1)], [np.zeros((5, 1), np.float32)], length=4, frame_skip=3)
