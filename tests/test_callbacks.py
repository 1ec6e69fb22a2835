"""Definition 1, the alpha schedule, and the phase transitions they drive during learn()."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_spaars import SPAARS
from sb3_spaars.spaars.curriculum import ReturnWindows, RNDPlateauDetector
from sb3_spaars.spaars.equations import alpha_schedule, rnd_plateau
from sb3_spaars.skills import CVAE


def test_rnd_plateau_is_definition_1():
    assert rnd_plateau(1.005, 1.0, tau=0.01)
    assert not rnd_plateau(1.02, 1.0, tau=0.01)
    assert not rnd_plateau(0.98, 1.0, tau=0.01)
    assert rnd_plateau(-0.995, -1.0, tau=0.01)  # relative to |r(T - W)|
    assert rnd_plateau(0.0, 0.0, tau=0.01) and not rnd_plateau(0.1, 0.0, tau=0.01)


@pytest.mark.parametrize("ratchet", [False, True])
def test_return_windows_test_the_first_window_or_the_last_accepted(ratchet):
    """Without the ratchet every window is tested against the first; with it a passed window becomes the reference
    (the accepted candidate's own return) and a failed one leaves it where it was."""
    windows = ReturnWindows(window=2, ratchet=ratchet)
    verdicts = [windows.add_return(r) for r in (10.0, 10.0, 30.0, 30.0, 20.0, 20.0)]
    first, better, between = [v for v in verdicts if v is not None]
    assert first.reference and better.passed and not better.reference
    assert between.passed is (not ratchet)  # above the first window, below the last accepted
    assert windows.reference == (30.0 if ratchet else 10.0)
    assert (windows.decisions, windows.failures) == (2, int(ratchet))


def test_return_windows_early_pass_needs_evidence_that_the_candidate_is_better():
    """With early_pass a window after the reference passes from its third return once its mean clears the reference by
    two standard errors of the difference; one that does not is decided at its end by the usual test, and a window
    that would pass at its end (no evidence of worse) does not pass early. The reference itself always fills."""
    windows = ReturnWindows(window=6, tolerance=2.0, early_pass=True)
    reference = [100.0, 110.0, 90.0, 105.0, 95.0, 100.0]
    assert [windows.add_return(r) for r in reference[:5]] == [None] * 5  # no early reference
    first = windows.add_return(reference[5])
    assert first is not None and first.reference and first.episodes == 6
    # Far above: 300, 310 are two returns (too few), the third decides.
    assert windows.add_return(300.0) is None and windows.add_return(310.0) is None
    early = windows.add_return(305.0)
    assert early is not None and early.passed and early.episodes == 3 and early.margin < 0
    assert (windows.decisions, windows.early_passes, windows.returns) == (1, 1, [])
    # Level with the reference: never clears it early, passes at the full window (within the tolerance).
    level = [windows.add_return(r) for r in (101.0, 99.0, 102.0, 98.0, 100.0, 100.0)]
    assert level[:5] == [None] * 5 and level[5] is not None and level[5].passed and level[5].episodes == 6
    # Far below: no early verdict either way; it fails at the window's end.
    low = [windows.add_return(r) for r in (10.0, 12.0, 11.0, 9.0, 10.0, 10.0)]
    assert low[:5] == [None] * 5 and low[5] is not None and not low[5].passed
    assert (windows.decisions, windows.failures, windows.early_passes) == (3, 1, 1)
    # Clearing the reference needs a spread to read: two returns far above are not enough, without early_pass none is.
    plain = ReturnWindows(window=6, tolerance=2.0)
    for r in reference:
        plain.add_return(r)
    assert [plain.add_return(r) for r in (300.0, 310.0, 305.0, 300.0, 310.0)] == [None] * 5


def test_detector_plateaus_only_after_a_flat_window():
    detector = RNDPlateauDetector(tau=0.01, window=5, ema_coef=0.5)
    for value in [10.0, 8.0, 6.0, 4.0, 3.0, 2.5]:
        detector.add_episode(value)
        assert not detector.plateaued  # still falling fast
    for _ in range(30):
        detector.add_episode(2.0)
    assert detector.plateaued
    assert len(detector.history) == 6  # only W + 1 averages are kept
    detector.add_episode(50.0)  # a burst of novelty
    assert not detector.plateaued
    assert detector.relative_change == pytest.approx(abs(detector.history[-1] - 2.0) / 2.0)  # the statistic it tested


def test_detector_relative_change_waits_for_a_full_window():
    detector = RNDPlateauDetector(tau=0.01, window=3, ema_coef=0.0)
    for value in (4.0, 3.0, 2.0):
        detector.add_episode(value)
        assert detector.relative_change is None
    detector.add_episode(1.0)
    assert detector.relative_change == pytest.approx(0.75)


@pytest.mark.parametrize(
    "step, expected",
    [(99, 0.0), (100, 0.0), (125, 0.25), (150, 0.5), (200, 1.0), (1000, 1.0)],
)
def test_linear_alpha_schedule(step, expected):
    assert alpha_schedule(step, start=100, length=100) == pytest.approx(expected)


def test_cosine_alpha_schedule():
    assert alpha_schedule(150, 100, 100, "cosine") == pytest.approx(0.5)
    assert alpha_schedule(125, 100, 100, "cosine") == pytest.approx(0.5 * (1 - math.cos(math.pi / 4)))
    assert alpha_schedule(100, 100, 0) == 1.0
    with pytest.raises(ValueError, match="Unknown alpha schedule .step.; choose one of"):
        alpha_schedule(1, 0, 10, "step")


class Recorder(BaseCallback):
    def __init__(self):
        super().__init__()
        self.rows = []

    def _on_step(self):
        self.rows.append((self.num_timesteps, self.model.phase, self.model.alpha))
        return True


def pendulum_spaars(**kwargs):
    env = gym.make("Pendulum-v1")  # 200-step episodes
    cvae = CVAE(3, 1, 1, env.action_space.low, env.action_space.high, hidden=(16,), allow_large_latent=True)
    policy_kwargs = {"net_arch": [16], **kwargs.pop("policy_kwargs", {})}
    return SPAARS("MlpPolicy", env, skill_model=cvae, learning_starts=50, policy_kwargs=policy_kwargs, seed=0, **kwargs)


def freeze_rnd_signal(model):
    """A controlled plateau: the predictor equals the target and never learns, so every error is exactly 0."""
    rnd = model.policy.rnd
    rnd.predictor.load_state_dict(rnd.target.state_dict())
    for group in rnd.optimizer.param_groups:
        group["lr"] = 0.0


def test_phase_1_ends_at_the_plateau_and_alpha_follows_the_schedule():
    model = pendulum_spaars(plateau_window=2, epsilon_bc=1e9, max_phase1_steps=10**6, alpha_steps=100)
    freeze_rnd_signal(model)
    recorder = Recorder()
    model.learn(800, callback=recorder)
    # Episodes end at steps 200, 400, 600: the third average makes a window of W = 2 episodes.
    assert model.phase_log[0] == (600, 2, "RND plateau and BC loss below epsilon_BC")
    assert model.phase_log[1] == (700, 3, "alpha reached 1")
    alphas = {step: alpha for step, _, alpha in recorder.rows}
    for step in (601, 625, 650, 699):
        assert alphas[step] == pytest.approx((step - 600) / 100)
    assert all(phase == 1 and alpha == 0.0 for step, phase, alpha in recorder.rows if step < 600)
    assert all(phase == 3 and alpha == 1.0 for step, phase, alpha in recorder.rows if step >= 700)


def test_phase_1_waits_for_the_bc_loss():
    model = pendulum_spaars(plateau_window=2, epsilon_bc=0.0, max_phase1_steps=700)
    freeze_rnd_signal(model)
    model.learn(800)
    assert model.plateau_detector.plateaued
    assert model.phase_log == [(700, 2, "max_phase1_steps")]  # the plateau alone is not enough


def test_gate_lockout_holds_for_warmup_steps():
    model = pendulum_spaars(variant="gate", warmup_steps=300, policy_kwargs={"n_critics": 4})
    recorder = Recorder()
    model.learn(500, callback=recorder)
    assert [step for step, phase, _ in recorder.rows if phase == 1] == list(range(1, 300))
    assert model.phase_log == [(300, 2, "warm-up lockout of 300 steps over")]
    assert model.phase == 2  # the gate never enters Phase 3
    assert np.isclose(model.alpha, 0.0)


def test_definition_1_is_a_relative_threshold_on_a_live_rnd_signal():
    """The predictor learns, so the errors are real and non-zero: Phase 1 ends at the third episode iff the relative
    change of the EMA over W = 2 episodes is below tau, here set just above and just below the run's own change."""
    settings = dict(plateau_window=2, epsilon_bc=1e9, max_phase1_steps=10**6, alpha_steps=10**6)

    def run(tau):
        th.manual_seed(0)  # the same CVAE each time
        model = pendulum_spaars(plateau_tau=tau, **settings)
        model.learn(600)
        return model

    probe = run(1e-12)
    history = probe.plateau_detector.history
    assert probe.phase == 1 and len(history) == 3 and history[0] > 0  # not the 0/0 branch
    change = abs(history[2] - history[0]) / abs(history[0])
    assert 1e-3 < change < 1.0
    above = run(change * 1.01)
    assert above.plateau_detector.history == history  # the same run up to the decision
    assert above.phase_log == [(600, 2, "RND plateau and BC loss below epsilon_BC")]
    below = run(change * 0.99)
    assert below.phase == 1 and below.phase_log == []


def test_a_detector_pickled_by_a_model_saved_before_the_curriculum_moved_still_loads():
    import pickle

    detector = RNDPlateauDetector(tau=0.2, window=3, ema=1.5, history=[2.0, 1.5])
    RNDPlateauDetector.__module__ = "sb3_spaars.callbacks"  # where models saved before the move pickled it from
    try:
        old_bytes = pickle.dumps(detector)
    finally:
        RNDPlateauDetector.__module__ = "sb3_spaars.spaars.curriculum"
    assert pickle.loads(old_bytes) == detector
