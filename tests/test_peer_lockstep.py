"""The project side of benchmarks.peer_lockstep: the weight map to d3rlpy's names, the fixed batches, and the
float-order patch that must leave the mathematics alone (d3rlpy's side needs its own venv and is not run here)."""

import contextlib

import numpy as np
import pytest
import torch as th
from test_peer import episodes_dataset

from benchmarks import peer_lockstep as lockstep
from sb3_spaars.common.ensemble import EnsembleCritic
from sb3_spaars.iql import IQL


def small_dataset():
    """600 transitions in 30 episodes, half of them falls: an update that ignored terminals would show in a few batches."""
    return episodes_dataset(lengths=(20,) * 30, falls=15, close_last=True)


def test_d3rlpy_names_carry_every_weight_in_d3rlpys_layout_and_back():
    source, target = lockstep.project_iql("hopper-medium", 100), lockstep.project_iql("hopper-medium", 100)
    source.actor.log_std.data.fill_(0.3)  # off its initial value, so the copy is seen
    arrays = lockstep.d3rlpy_named(source)
    assert arrays["q/1._encoder._layers.0.weight"].shape == (256, 14)  # nn.Linear's (out, in), obs then action
    assert arrays["qt/0._fc.weight"].shape == (1, 256) and arrays["policy/_logstd"].shape == (1, 3)
    assert arrays["policy/_mu.weight"].shape == (3, 256) and arrays["v/_encoder._layers.2.bias"].shape == (256,)
    batches = lockstep.make_batches(small_dataset(), steps=1, batch_size=8)
    for net in (target.actor, target.critic, target.value):  # target starts elsewhere: a map that drops a weight shows
        for p in net.parameters():
            p.data.normal_()
    before = lockstep.probe(target, batches["probe_obs"], batches["probe_act"])
    lockstep.load_d3rlpy_named(target, arrays)
    after, expected = (lockstep.probe(m, batches["probe_obs"], batches["probe_act"]) for m in (target, source))
    for key in expected:
        np.testing.assert_array_equal(after[key], expected[key])
        assert not np.allclose(before[key], expected[key])
    for key, value in lockstep.d3rlpy_named(target).items():
        np.testing.assert_array_equal(value, arrays[key])


def test_batches_scale_rewards_by_the_return_range_and_keep_terminals():
    dataset = small_dataset()
    batches = lockstep.make_batches(dataset, steps=3, batch_size=16, seed=4)
    assert batches["obs"].shape == (3, 16, 11) and batches["probe_obs"].shape == (2048, 11)
    rows = np.random.default_rng(4).integers(0, dataset.n_transitions, size=(3, 16))
    scale = 1000.0 / np.ptp(dataset.episode_returns())
    np.testing.assert_allclose(batches["rew"], dataset["rewards"][rows] * scale, rtol=1e-6)
    np.testing.assert_array_equal(batches["term"], dataset["terminals"][rows])
    np.testing.assert_array_equal(batches["next_obs"], dataset["next_observations"][rows])


def test_buffer_fingerprint_counts_what_d3rlpy_keeps_of_the_buffer():
    dataset = small_dataset()
    model = IQL("MlpPolicy", "hopper-medium", offline_data=dataset, offline_steps=0, buffer_size=1000)
    fingerprint = lockstep.buffer_fingerprint(model)
    kept = ~dataset["timeouts"] | dataset["terminals"]  # a time-limited episode's last transition has no s' in d3rlpy
    assert fingerprint["transitions"] == kept.sum() == 600 - 15 and fingerprint["terminals"] == 15
    assert fingerprint["reward_sum"] == pytest.approx(dataset["rewards"][kept].astype(np.float64).sum(), rel=1e-6)
    np.testing.assert_allclose(fingerprint["observation_sum"], dataset["observations"][kept].sum(0), rtol=1e-5, atol=1e-4)
    falls = dataset["terminals"]
    np.testing.assert_allclose(
        fingerprint["next_observation_sum"], dataset["next_observations"][kept & ~falls].sum(0), rtol=1e-5, atol=1e-4
    )
    assert fingerprint["return_range"] == pytest.approx(np.ptp(dataset.episode_returns()))
    assert lockstep.fingerprint_difference(fingerprint, fingerprint)["observation_sum"] == 0.0


def test_buffer_transitions_are_d3rlpys_rows_in_order_and_a_mispairing_the_sums_miss_shows():
    dataset = small_dataset()
    model = IQL("MlpPolicy", "hopper-medium", offline_data=dataset, offline_steps=0, buffer_size=1000)
    rows = lockstep.buffer_transitions(model)
    kept, falls = ~dataset["timeouts"] | dataset["terminals"], dataset["terminals"]
    expected_next = np.where(falls[:, None], 0.0, dataset["next_observations"])[kept]
    assert rows.shape == (600 - 15, 11 + 3 + 1 + 11 + 1) and rows.dtype == np.float32
    np.testing.assert_array_equal(rows[:, :11], dataset["observations"][kept].astype(np.float32))
    np.testing.assert_array_equal(rows[:, 14], dataset["rewards"][kept].astype(np.float32))
    np.testing.assert_array_equal(rows[:, 15:26], expected_next.astype(np.float32))
    np.testing.assert_array_equal(rows[:, 26], falls[kept])
    assert lockstep.transition_agreement(rows, rows.copy())["rows_differing"] == 0
    swapped = rows.copy()
    swapped[[3, 7], 14] = swapped[[7, 3], 14]  # two rewards traded between transitions: every sum is unchanged
    assert lockstep.transition_agreement(swapped, rows) == {"rows": 585, "rows_d3rlpy": 585, "rows_differing": 2}
    assert lockstep.transition_agreement(rows[:-1], rows)["rows_differing"] is None


def test_d3rlpy_float_order_changes_rounding_only_and_is_undone_after():
    batches = lockstep.make_batches(small_dataset(), steps=30, batch_size=32)
    start = lockstep.d3rlpy_named(lockstep.project_iql("hopper-medium", 100))

    def trained(float_order=False, **settings):
        model = lockstep.project_iql("hopper-medium", 100)
        for key, value in settings.items():
            setattr(model, key, value)
        lockstep.load_d3rlpy_named(model, start)
        with lockstep.d3rlpy_float_order() if float_order else contextlib.nullcontext():
            return lockstep.train_on(model, batches, [30])[30]

    as_is, reordered = trained(), trained(float_order=True)
    other_math = trained(q_target_value="updated")  # a real change of the update: the bar the patch must stay under
    for name in ("v", "q", "mean"):
        key = f"probe/{name}"
        rounding = np.abs(reordered[key] - as_is[key]).max()
        assert rounding < 1e-3 * max(1.0, np.abs(as_is[key]).max()), name
        if name != "mean":  # 30 steps move the actor too little for a critic-side change to stand out from rounding
            assert rounding < 0.1 * np.abs(other_math[key] - as_is[key]).max(), name
    model = lockstep.project_iql("hopper-medium", 100)  # the patch is gone: the batched-matmul critic is back
    with lockstep.d3rlpy_float_order():
        patched = EnsembleCritic.quantiles
    assert EnsembleCritic.quantiles is not patched and model.td_target.__func__ is IQL.td_target


def test_evaluation_check_plays_a_saved_policy_and_this_iql_carrying_its_weights_alike(tmp_path):
    weights = lockstep.d3rlpy_named(lockstep.project_iql("hopper-medium", 100))
    layers = [
        (th.as_tensor(weights[f"policy/{n}.weight"]), th.as_tensor(weights[f"policy/{n}.bias"]))
        for n in ("_encoder._layers.0", "_encoder._layers.2", "_mu")
    ]

    def greedy(obs: th.Tensor) -> th.Tensor:  # d3rlpy's saved policy: tanh of the mean network's output
        h = th.relu(th.nn.functional.linear(obs, *layers[0]))
        h = th.relu(th.nn.functional.linear(h, *layers[1]))
        return th.tanh(th.nn.functional.linear(h, *layers[2]))

    th.jit.trace(greedy, th.zeros(1, 11)).save(str(tmp_path / "policy.pt"))
    returns = lockstep.evaluation_check("hopper-medium", tmp_path / "policy.pt", weights, episodes=2)
    np.testing.assert_allclose(returns["sb3_spaars"], returns["d3rlpy_torchscript"], rtol=1e-4)
    weights["policy/_mu.bias"] = weights["policy/_mu.bias"] + 0.5  # another policy plays differently: the check can fail
    other = lockstep.evaluation_check("hopper-medium", tmp_path / "policy.pt", weights, episodes=2)
    assert not np.allclose(other["sb3_spaars"], other["d3rlpy_torchscript"], rtol=1e-4)


def test_perturbation_moves_every_weight_by_about_an_ulp():
    arrays = {"w": np.ones((64, 64), dtype=np.float32)}
    moved = lockstep.perturbed(arrays)["w"]
    assert moved.dtype == np.float32 and 0 < np.abs(moved - 1).max() < 1e-6 and (moved != 1).mean() > 0.3
    with pytest.raises(KeyError):
        lockstep.load_d3rlpy_named(lockstep.project_iql("hopper-medium", 100), arrays)  # names it does not know
