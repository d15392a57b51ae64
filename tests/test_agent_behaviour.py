"""iu.agent.behaviour: OU noise statistics and the head schedules."""

import numpy as np
import pytest

from iu.agent import SCHEDULES, OrnsteinUhlenbeck, make_schedule


def test_ou_mean_reversion_without_noise():
    ou = OrnsteinUhlenbeck(2, theta=0.15, sigma=0.0, rng=0)
    ou.x[:] = [1.0, -2.0]
    for _ in range(10):
        x = ou.sample()
    np.testing.assert_allclose(x, np.array([1.0, -2.0]) * 0.85 ** 10, rtol=1e-6)
    ou.reset()
    assert np.all(ou.x == 0)


def test_ou_stationary_statistics():
    """Discrete OU: mean 0, variance sigma^2 / (1 - (1 - theta)^2), lag-1 autocorrelation 1 - theta."""
    ou = OrnsteinUhlenbeck(2, theta=0.15, sigma=0.2, rng=1)
    xs = np.array([ou.sample() for _ in range(40_000)])[1000:]
    var = 0.2 ** 2 / (1 - 0.85 ** 2)
    assert np.abs(xs.mean(axis=0)).max() < 0.05
    np.testing.assert_allclose(xs.var(axis=0), var, rtol=0.1)
    lag1 = np.mean(xs[1:] * xs[:-1], axis=0) / xs.var(axis=0)
    np.testing.assert_allclose(lag1, 0.85, atol=0.02)
    assert xs.dtype == np.float32 and xs.shape[1] == 2


def test_ou_state_round_trip():
    a = OrnsteinUhlenbeck(2, rng=3)
    for _ in range(5):
        a.sample()
    b = OrnsteinUhlenbeck(2, rng=4)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal([a.sample() for _ in range(3)], [b.sample() for _ in range(3)])


def _episode(schedule, rewards_per_step, learner=None, obs=None):
    heads = [schedule.start_episode(obs, learner)]
    for r in rewards_per_step:
        heads.append(schedule.step(np.asarray(r, dtype=np.float32)))
    return heads


def test_fixed_follows_the_intentional_head():
    s = make_schedule("fixed", 5, 3, rng=0)
    assert set(_episode(s, np.ones((20, 5)))) == {3}


def test_random_episode_one_head_per_episode_uniform():
    s = make_schedule("random-episode", 4, 0, rng=0)
    firsts = []
    for _ in range(400):
        heads = _episode(s, np.ones((5, 4)))
        assert len(set(heads)) == 1
        firsts.append(heads[0])
    assert np.bincount(firsts, minlength=4).min() > 70


def test_switch_on_success():
    s = make_schedule("switch-on-success", 4, 2, rng=0)
    assert s.start_episode() == 2
    assert s.step(np.array([1.0, 1.0, 0.0, 1.0])) == 2  # only the followed head's reward counts
    new = s.step(np.array([0.0, 0.0, 0.5, 0.0]))
    assert new != 2  # success: switch to another head
    assert s.step(np.zeros(4)) == new
    assert s.start_episode() == 2  # every episode starts on the intentional head
    draws = [make_schedule("switch-on-success", 4, 2, rng=i).step(np.array([0, 0, 1.0, 0])) for i in range(300)]
    assert set(draws) == {0, 1, 3}
    assert make_schedule("switch-on-success", 1, 0, rng=0).step(np.ones(1)) == 0


def test_uniform_mixture_redraws_every_step():
    s = make_schedule("uniform", 3, 0, rng=0)
    heads = _episode(s, np.zeros((3000, 3)))
    counts = np.bincount(heads, minlength=3)
    assert counts.min() > 900
    assert np.mean(np.diff(heads) != 0) > 0.6  # 2/3 expected


def test_segment_redraws_every_n_steps_and_resumes():
    s = make_schedule("segment", 4, 0, rng=0, steps=5)
    heads = _episode(s, np.zeros((40, 4)))
    # Constant within each block of 5 steps.
    for k in range(0, 40, 5):
        assert len(set(heads[k:k + 5])) == 1
    # At step 5 a fresh uniform draw: another head 3/4 of the time, each head about 1/4.
    episodes = [_episode(s, np.zeros((9, 4))) for _ in range(800)]
    assert 0.65 < np.mean([e[5] != e[0] for e in episodes]) < 0.85
    assert np.bincount([e[5] for e in episodes], minlength=4).min() > 150
    # A new episode restarts the count: after a 3-step episode, the next one's first 5 steps
    # (not 2) follow its first head.
    for _ in range(50):
        _episode(s, np.zeros((3, 4)))
        assert len(set(_episode(s, np.zeros((4, 4))))) == 1
    # steps 1 is the uniform mixture.
    assert np.mean(np.diff(_episode(make_schedule("segment", 3, 0, rng=1, steps=1), np.zeros((600, 3)))) != 0) > 0.6
    # A resumed schedule continues the same segment: the count and the generator travel.
    a = make_schedule("segment", 4, 0, rng=3, steps=7)
    _episode(a, np.zeros((10, 4)))
    b = make_schedule("segment", 4, 0, rng=4, steps=7)
    b.load_state_dict(a.state_dict())
    assert b.count == a.count == 3 and b.head == a.head
    rest = np.zeros((60, 4))
    ha, hb = [a.step(r) for r in rest], [b.step(r) for r in rest]
    assert ha == hb and len(set(ha)) > 1
    assert len(set(ha[:3])) == 1 and ha[3] == ha[4]  # the old segment ends after 4 more steps
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="steps >= 1"):
            make_schedule("segment", 4, 0, steps=bad)


def test_segment_uniform_and_composed_draw_only_from_the_heads_given():
    """`heads` restricts the draw, each of them about equally often; without it the draws are
    the uniform ones over all K (the same generator calls: runs without it are unchanged)."""
    for name, kw in (("segment", {"steps": 3}), ("uniform", {})):
        s = make_schedule(name, 8, 7, rng=0, heads=[1, 4, 7], **kw)
        heads = _episode(s, np.zeros((3000, 8)))
        counts = np.bincount(heads, minlength=8)
        assert set(heads) == {1, 4, 7} and counts[[1, 4, 7]].min() > 800
    composed = make_schedule("composed", 8, 7, rng=0, heads=[2, 5], composed_prob=0.0)
    assert set(_episode_composed(composed, 400, _ChoosingLearner(), np.zeros((1, 4)))) == {2, 5}
    a, b = make_schedule("segment", 8, 0, rng=5, steps=2), make_schedule("segment", 8, 0, rng=5, steps=2,
                                                                       heads=list(range(8)))
    assert _episode(a, np.zeros((200, 8))) == _episode(b, np.zeros((200, 8)))
    for bad in ([], [1, 1], [8], [-1], [True], [1.5]):
        with pytest.raises(ValueError, match="distinct head indices in \\[0, 8\\)"):
            make_schedule("segment", 8, 0, heads=bad)
    with pytest.raises(ValueError, match="learned"):
        make_schedule("learned", 8, 0, heads=[1])


class _FakeLearner:
    def __init__(self, q):
        self.q = np.asarray(q, dtype=np.float32)

    def q_values(self, obs):
        return np.repeat(self.q[None], len(obs), axis=0)


def test_adaptive_favours_low_values_and_keeps_the_intentional_head():
    s = make_schedule("adaptive", 4, 0, rng=0, temperature=0.5, intentional_prob=0.3)
    learner = _FakeLearner([5.0, 10.0, 0.0, 10.0])
    p = s.probabilities(learner.q)
    assert p.sum() == pytest.approx(1.0) and p[0] >= 0.3
    assert p[2] > p[1] and p[1] == pytest.approx(p[3])
    heads = [s.start_episode(np.zeros(8), learner) for _ in range(2000)]
    np.testing.assert_allclose(np.bincount(heads, minlength=4) / 2000, p, atol=0.04)
    assert s.step(np.ones(4)) == heads[-1]  # fixed within the episode
    # Scale-free: multiplying every value by 100 changes nothing.
    np.testing.assert_allclose(s.probabilities(learner.q * 100), p, rtol=1e-4)
    with pytest.raises(ValueError):
        s.start_episode(None, None)


def test_learned_schedule_is_the_segment_schedule_until_the_intentional_task_is_rewarded():
    s = make_schedule("learned", 4, 2, rng=0, steps=5)
    episodes = [_episode(s, np.zeros((10, 4))) for _ in range(800)]
    for heads in episodes[:20]:
        assert len(set(heads[:5])) == 1 and len(set(heads[5:10])) == 1  # one head per segment
    assert np.bincount([e[0] for e in episodes], minlength=4).min() > 150
    assert 0.65 < np.mean([e[5] != e[0] for e in episodes]) < 0.85
    assert all((q == 0).all() for q in s.table.values())


def test_learned_schedule_table_holds_monte_carlo_returns_of_the_intentional_task():
    """Q(c, i) moves by `rate` towards the intentional task's mean reward per step from the
    choice to the episode's end; the other heads' rewards do not count."""
    s = make_schedule("learned", 3, 1, rng=0, steps=2, memory=1, temperature=0.5, rate=0.5)
    r = np.array([0.0, 1.0, 0.5, 0.0, 0.25, 0.0])  # the intentional head's rewards over a 6-step episode
    heads = [s.start_episode()]
    for t, reward in enumerate(r):
        heads.append(s.step(np.array([5.0, reward, 5.0])))
    # Choices at steps 0, 2 and 4, each conditioned on the one before (none for the first), and
    # one after the episode's last step, never followed.
    followed = [((), heads[0], 0), ((heads[0],), heads[2], 2), ((heads[2],), heads[4], 4)]
    assert s.choices == followed + [((heads[4],), heads[6], 6)]
    assert heads[0] == heads[1] and heads[2] == heads[3] and heads[4] == heads[5]
    s.start_episode()  # learns from the finished episode, then chooses
    expected: dict = {}
    for context, head, t in followed:
        q = expected.setdefault(context, np.zeros(3))
        q[head] += 0.5 * (r[t:].mean() - q[head])
    assert s.table.keys() == expected.keys()  # the unfollowed choice is not learned from
    for context, q in expected.items():
        np.testing.assert_allclose(s.table[context], q)
    assert s.table[()][heads[0]] == pytest.approx(0.5 * r.mean())
    # The temperature is in units of the table's largest |Q|.
    scale = max(np.abs(q).max() for q in expected.values())
    logits = (s.table[()] - s.table[()].max()) / (0.5 * scale)
    np.testing.assert_allclose(s.probabilities(()), np.exp(logits) / np.exp(logits).sum())
    np.testing.assert_allclose(s.probabilities((9,)), np.full(3, 1 / 3))  # a context not met
    # Scale-free: the same episode with rewards 100 times larger gives the same distributions.
    big = make_schedule("learned", 3, 1, rng=0, steps=2, memory=1, temperature=0.5, rate=0.5)
    _episode(big, np.outer(r, [0.0, 100.0, 0.0]))
    big.start_episode()
    for context in expected:
        np.testing.assert_allclose(big.probabilities(context), s.probabilities(context))


def test_learned_schedule_learns_the_sequence_that_reaches_the_intentional_reward():
    """A toy task whose reward needs head 0 then head 3 (3 segments of 4 steps): the schedule
    comes to choose 3 after 0 far more often than uniformly."""
    s = make_schedule("learned", 5, 4, rng=1, steps=4, memory=1, temperature=0.25, rate=0.2)
    late = []
    for episode in range(600):
        heads = [s.start_episode()]
        for t in range(12):
            prev = heads[t - 4] if t >= 4 else None
            reward = float(t >= 4 and heads[t] == 3 and prev == 0)
            heads.append(s.step(np.array([0, 0, 0, 0, reward], dtype=np.float32)))
        if episode >= 400:
            late.append(heads[:12])
    after_zero = [h[4] for h in late if h[0] == 0] + [h[8] for h in late if h[4] == 0]
    assert np.mean(np.asarray(after_zero) == 3) > 0.6  # uniform: 0.2
    assert np.mean([h[0] == 0 for h in late]) > 0.3  # starting with head 0 is learned too


def test_learned_schedule_resumes_mid_episode_and_checks_its_options():
    a = make_schedule("learned", 4, 0, rng=3, steps=3)
    rng = np.random.default_rng(0)
    for _ in range(30):
        _episode(a, rng.random((9, 4)))
    a.start_episode()
    a.step(np.ones(4))
    b = make_schedule("learned", 4, 0, rng=4, steps=3)
    b.load_state_dict(a.state_dict())
    assert b.table.keys() == a.table.keys() and all((b.table[k] == a.table[k]).all() for k in a.table)
    rest = rng.random((40, 4))
    ha = [a.step(r) for r in rest[:20]] + _episode(a, rest[20:])
    hb = [b.step(r) for r in rest[:20]] + _episode(b, rest[20:])
    assert ha == hb and all((b.table[k] == a.table[k]).all() for k in a.table)
    # Between episodes (after the last step, before the next start), as a training checkpoint.
    c = make_schedule("learned", 4, 0, rng=5, steps=3)
    c.load_state_dict(a.state_dict())
    assert c.rewards and c.choices and c.start_episode() == a.start_episode()
    assert all((c.table[k] == a.table[k]).all() for k in a.table) and any(q.any() for q in a.table.values())
    for bad in (dict(steps=0), dict(memory=-1), dict(memory=1.5), dict(temperature=0), dict(rate=0), dict(rate=2)):
        with pytest.raises(ValueError, match="learned schedule needs"):
            make_schedule("learned", 4, 0, **bad)


def test_schedules_by_name_and_state_round_trip():
    assert set(SCHEDULES) == {"fixed", "random-episode", "switch-on-success", "uniform", "segment", "adaptive",
                              "learned", "composed"}
    from iu.experiments import sweep

    assert sweep.SCHEDULES == tuple(SCHEDULES)  # the sweep's list without importing the agent
    with pytest.raises(ValueError, match="fixed.*random-episode.*switch-on-success.*uniform.*segment.*adaptive.*learned"
                                         ".*composed"):
        make_schedule("greedy", 3, 0)
    with pytest.raises(ValueError):
        make_schedule("fixed", 3, 3)
    with pytest.raises(ValueError):
        make_schedule("fixed", 3, 0, temperature=2.0)
    a = make_schedule("uniform", 5, 0, rng=1)
    _episode(a, np.zeros((7, 5)))
    b = make_schedule("uniform", 5, 0, rng=2)
    b.load_state_dict(a.state_dict())
    assert _episode(a, np.zeros((10, 5)))[1:] == _episode(b, np.zeros((10, 5)))[1:]


class _ChoosingLearner:
    """critic_choice picks head `int(obs[0])` and records what it was asked."""

    def __init__(self):
        self.asked = []

    def critic_choice(self, obs, heads, others_only=False):
        self.asked.append((np.array(obs), np.array(heads), others_only))
        return np.array([int(obs[0, 0])])


def test_composed_schedule_follows_the_intentional_critics_choice_in_its_episodes():
    learner = _ChoosingLearner()
    s = make_schedule("composed", 5, 4, rng=0, steps=6, hold=3, composed_prob=1.0)
    obs = [np.full(2, float(t % 5)) for t in range(13)]  # the critic's choice at step t: t % 5
    heads = [s.start_episode(obs[0], learner)] + [s.step(np.zeros(5), obs[t], learner) for t in range(1, 13)]
    # Chosen at the start and after every third step, held in between.
    assert heads == [0, 0, 0, 3, 3, 3, 1, 1, 1, 4, 4, 4, 2]
    assert all(h.tolist() == [4] and not others for _, h, others in learner.asked)  # the intentional critic
    # After an episode's last step (obs None) no choice is made: the next start makes it.
    asked = len(learner.asked)
    assert [s.step(np.zeros(5), None, learner) for _ in range(2)] == [2, 2] and len(learner.asked) == asked
    # The learner is needed in every episode, composed or not (and obs at the start).
    never = make_schedule("composed", 5, 4, rng=0, composed_prob=0.0)
    with pytest.raises(ValueError, match="needs the observation and learner at start_episode"):
        never.start_episode(np.zeros(2), None)
    never.start_episode(np.zeros(2), learner)
    with pytest.raises(ValueError, match="needs the learner at step"):
        never.step(np.zeros(5), np.zeros(2))
    # One head: nothing to choose, the critic is not asked.
    one = make_schedule("composed", 1, 0, rng=0, composed_prob=1.0)
    assert set(_episode_composed(one, 12, learner, np.zeros(2))) == {0} and len(learner.asked) == asked


def _episode_composed(schedule, steps, learner, obs):
    return [schedule.start_episode(obs, learner)] + [schedule.step(np.zeros(schedule.num_heads), obs, learner)
                                                     for _ in range(steps)]


def test_composed_schedule_mixes_composed_and_segment_episodes_and_resumes():
    learner = _ChoosingLearner()
    s = make_schedule("composed", 4, 0, rng=1, steps=5, hold=2, composed_prob=0.3)
    kinds = []
    for _ in range(400):
        heads = _episode_composed(s, 19, learner, np.zeros(2))
        kinds.append(s.composed)
        if s.composed:
            assert set(heads) == {0}  # the fake critic always picks head 0
        else:  # the segment schedule: a head drawn every 5 steps
            assert all(len(set(heads[i:i + 5])) == 1 for i in range(0, 20, 5))
    assert abs(np.mean(kinds) - 0.3) < 0.07
    assert len(learner.asked) == 10 * sum(kinds)  # only composed episodes ask the critic, once per hold
    # Mid-episode state travels, in a composed episode and in a segment one: the episode's kind,
    # the count and the generator.
    for composed in (True, False):
        a = make_schedule("composed", 4, 0, rng=2, steps=5, hold=2, composed_prob=0.5)
        while True:
            _episode_composed(a, 7, learner, np.ones(2))
            if a.composed == composed:
                break
        b = make_schedule("composed", 4, 0, rng=3, steps=5, hold=2, composed_prob=0.5)
        b.composed = not composed
        b.load_state_dict(a.state_dict())
        assert (b.composed, b.count, b.head) == (a.composed, a.count, a.head) and a.count == (1 if composed else 2)
        rest = [np.full(2, float(t % 4)) for t in range(30)]
        steps_a = [a.step(np.zeros(4), o, learner) for o in rest]
        assert steps_a == [b.step(np.zeros(4), o, learner) for o in rest]
        if composed:  # saved one step into a hold of 2: the fake critic's choices at every second step
            assert steps_a[0::2] == steps_a[1::2] == [int(o[0]) for o in rest[0::2]]
    for bad in (dict(hold=0), dict(hold=1.5), dict(composed_prob=1.5), dict(steps=0)):
        with pytest.raises(ValueError, match="needs"):
            make_schedule("composed", 4, 0, **bad)
