"""iu.agent.replay: the ring, uniform seeded sampling, checkpoints."""

import numpy as np
import pytest
import torch

from iu.agent import ReplayBuffer


pytestmark = pytest.mark.usefixtures("one_thread")


def _fill(buf, n, start=0):
    for t in range(start, start + n):
        buf.add(np.full(3, t), np.full(2, -t), np.arange(4) + 10 * t, np.full(3, t + 0.5), terminal=(t % 3 == 0))


def _same(a, b) -> bool:
    """Two batches hold equal tensors (and None in the same fields)."""
    return all((x is None and y is None) or (x is not None and y is not None and torch.equal(x, y))
               for x, y in zip(a, b))


def test_wraparound_overwrites_oldest():
    buf = ReplayBuffer(5, obs_dim=3, action_dim=2, num_rewards=4, seed=0)
    _fill(buf, 7)
    assert len(buf) == 5
    b = buf.sample(200)
    t = b.obs[:, 0]
    assert set(t.tolist()) == {2.0, 3.0, 4.0, 5.0, 6.0}  # 0 and 1 were overwritten
    # Every field of a sampled row belongs to the same transition, K-wide rewards intact.
    torch.testing.assert_close(b.obs, t[:, None].expand(-1, 3))
    torch.testing.assert_close(b.action, -t[:, None].expand(-1, 2))
    torch.testing.assert_close(b.rewards, torch.arange(4.0) + 10 * t[:, None])
    torch.testing.assert_close(b.next_obs, t[:, None].expand(-1, 3) + 0.5)
    torch.testing.assert_close(b.terminal, (t % 3 == 0).float())
    torch.testing.assert_close(b.discount_mask, 1 - b.terminal)
    assert b.obs.dtype == torch.float32 and b.rewards.shape == (200, 4) and b.terminal.shape == (200,)


def test_sample_only_filled_rows_and_uniform():
    buf = ReplayBuffer(100, 3, 2, 4, seed=0)
    _fill(buf, 10)
    t = buf.sample(5000).obs[:, 0].numpy()
    assert t.min() >= 0 and t.max() <= 9
    counts = np.bincount(t.astype(int), minlength=10)
    assert counts.min() > 400 and counts.max() < 600  # 500 expected each


def test_sampling_is_seeded():
    a, b, c = (ReplayBuffer(50, 3, 2, 4, seed=s) for s in (1, 1, 2))
    for buf in (a, b, c):
        _fill(buf, 30)
    sa, sb, sc = a.sample(16), b.sample(16), c.sample(16)
    assert torch.equal(sa.obs, sb.obs) and not torch.equal(sa.obs, sc.obs)


def test_state_dict_round_trip():
    buf = ReplayBuffer(5, 3, 2, 4, seed=3)
    _fill(buf, 7)
    buf.sample(4)
    state = buf.state_dict()
    assert state["data"].shape[0] == 5
    other = ReplayBuffer(5, 3, 2, 4, seed=99)
    other.load_state_dict(state)
    assert len(other) == 5
    assert _same(buf.sample(8), other.sample(8))
    _fill(buf, 2, start=7), _fill(other, 2, start=7)  # the ring position came along too
    assert _same(buf.sample(8), other.sample(8))
    partial = ReplayBuffer(5, 3, 2, 4)
    _fill(partial, 2)
    assert partial.state_dict()["data"].shape[0] == 2  # only the filled part
    with pytest.raises(ValueError):
        ReplayBuffer(6, 3, 2, 4).load_state_dict(state)
    # reseed: a loaded buffer draws as a fresh buffer of that seed with the same contents does
    fresh, loaded = ReplayBuffer(5, 3, 2, 4, seed=11), ReplayBuffer(5, 3, 2, 4)
    _fill(fresh, 7)  # the saved buffer's contents
    loaded.load_state_dict(state)
    loaded.reseed(11)
    assert _same(fresh.sample(8), loaded.sample(8))
    loaded.reseed(12)
    other.load_state_dict(state)
    assert not _same(loaded.sample(8), other.sample(8))


def test_state_dict_loads_with_weights_only(tmp_path):
    buf = ReplayBuffer(5, 3, 2, 4, seed=3)
    _fill(buf, 3)
    torch.save(buf.state_dict(), tmp_path / "replay.pt")
    other = ReplayBuffer(5, 3, 2, 4)
    other.load_state_dict(torch.load(tmp_path / "replay.pt", weights_only=True))
    assert _same(buf.sample(8), other.sample(8))


def test_add_batch_equals_adds():
    a, b = ReplayBuffer(5, 3, 2, 4), ReplayBuffer(5, 3, 2, 4)
    _fill(a, 2)
    _fill(b, 2)
    _fill(a, 9, start=2)
    t = np.arange(2, 11, dtype=np.float32)
    b.add_batch(np.repeat(t[:, None], 3, 1), np.repeat(-t[:, None], 2, 1), np.arange(4) + 10 * t[:, None],
                np.repeat(t[:, None], 3, 1) + 0.5, t % 3 == 0)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["pos"] == sb["pos"] and sa["size"] == sb["size"]
    assert torch.equal(sa["data"], sb["data"])


def test_bad_input():
    with pytest.raises(ValueError):
        ReplayBuffer(0, 3, 2, 4)
    buf = ReplayBuffer(5, 3, 2, 4)
    with pytest.raises(ValueError):
        buf.sample(1)  # empty
    with pytest.raises(ValueError):
        buf.add(np.zeros(3), np.zeros(2), np.zeros(5), np.zeros(3), False)  # 5 rewards, not 4
