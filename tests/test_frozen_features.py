"""The frozen-feature cache: each buffer row's p(z | s), p(z | s') and embedding, equal to what a batch computes."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_spaars import SPAARS
from sb3_spaars.skills import CVAE, OPAL
from sb3_spaars.spaars.frozen_features import FrozenFeatureCache


def skill(kind):
    space = gym.make("hopper-medium").action_space
    th.manual_seed(0)
    if kind == "opal":
        return OPAL(11, 3, 2, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1)
    return CVAE(11, 3, 2, space.low, space.high, hidden=(16,))


def hopper_spaars(kind="cvae", **kwargs):
    settings = {"learning_starts": 50, "seed": 0, "buffer_size": 300, "policy_kwargs": {"net_arch": [16]}, **kwargs}
    return SPAARS("MlpPolicy", "hopper-medium", skill_model=skill(kind), **settings)


@pytest.mark.parametrize("kind", ["cvae", "opal"])
def test_cached_rows_equal_what_a_batch_computes_after_the_buffer_wraps(kind):
    model = hopper_spaars(kind)
    model.learn(450)  # 300 rows: the last 150 overwrote rows the cache had filled
    buffer, policy = model.replay_buffer, model.policy
    assert buffer.full and model._frozen_features is not None
    rows = np.random.default_rng(1).integers(0, buffer.buffer_size, size=64)
    cached = model.frozen_features.lookup(buffer, rows)
    obs = th.as_tensor(buffer.observations[rows, 0]).float()
    next_obs = th.as_tensor(buffer.next_observations[rows, 0]).float()
    actions = th.as_tensor(buffer.actions[rows, 0])
    with th.no_grad():
        for got, want in zip(cached.prior, policy.skill_model.prior(obs), strict=True):
            assert th.equal(got, want)
        for got, want in zip(cached.next_prior, policy.skill_model.prior(next_obs), strict=True):
            assert th.equal(got, want)
        assert th.equal(cached.embedding, policy.skill_model.embed_step(obs, policy.to_env_scale(actions)))


def test_a_row_written_again_is_recomputed():
    model = hopper_spaars()
    model.learn(100)
    buffer, cache = model.replay_buffer, model.frozen_features
    row = np.array([3])
    before = cache.lookup(buffer, row).prior[0].clone()
    buffer.observations[3, 0] += 1.0  # an edit the cache is told of, as _store_transition tells it of each add
    assert th.equal(cache.lookup(buffer, row).prior[0], before)
    cache.forget(3)
    assert not th.equal(cache.lookup(buffer, row).prior[0], before)


@pytest.mark.parametrize("variant", ["schedule", "gate"])
def test_the_cache_trains_exactly_what_per_batch_features_train(variant):
    runs = {}
    for cached in (True, False):
        model = hopper_spaars(variant=variant, warmup_steps=150, frozen_feature_cache=cached)
        model.learn(400)  # the buffer wraps at 300; the gate leaves its lockout at 150
        assert (model._frozen_features is not None) == cached
        runs[cached] = model.policy.state_dict()
    assert runs[True].keys() == runs[False].keys()
    for key, tensor in runs[True].items():
        assert th.equal(tensor, runs[False][key]), key


def test_buffers_whose_batches_are_not_their_rows_are_computed_per_batch():
    one_env = hopper_spaars(optimize_memory_usage=True, replay_buffer_kwargs={"handle_timeout_termination": False})
    one_env.learn(60)
    assert not FrozenFeatureCache.supports(one_env.replay_buffer, None)
    assert one_env.sample_batch(16)[2] is None
    plain = hopper_spaars()
    plain.learn(60)
    assert plain.sample_batch(16)[2] is not None
