"""The published version's MuJoCo protocol (issue 34): the subsampling and its held-out
steps, Sigma from them, DAgger's squared beta and DAgger-B's acting learner, the experts'
files, and a tiny end-to-end run of ``dartil expert train`` and ``reproduce``."""

import json

import gymnasium as gym
import numpy as np
import pytest
from tests.claim_rows import claim_rows
from tests.forked_cli import DARTIL, run_cli

import dartil
from dartil.experiments.specs import FigureSpec, figure_spec
from dartil.experts import ExpertCardError, ExpertPolicy, load_expert
from dartil.rollout import RolloutBatch, subsample_steps

mujoco = pytest.importorskip("mujoco")


def _batch(lengths):
    """A recorded batch of episodes of these lengths: observation = (episode, t)."""
    episodes = np.concatenate([np.full(n, e) for e, n in enumerate(lengths)])
    steps = np.concatenate([np.arange(n) for n in lengths])
    observations = np.stack([episodes, steps], axis=1).astype(float)
    n = len(steps)
    return RolloutBatch(
        observations,
        observations[:, :1] * 0.0,
        observations[:, :1] * 0.0,
        np.zeros(n, int),
        episodes,
        steps,
        np.zeros(len(lengths)),
        np.asarray(lengths),
        np.zeros(len(lengths)),
        rewards=np.zeros(n),
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
    )


def test_the_subsampling_keeps_every_tenth_step_from_a_random_offset():
    batch = _batch([500, 500, 37])
    kept = subsample_steps(batch, 10, np.random.default_rng(0))
    for e, length in enumerate([500, 500, 37]):
        steps = batch.steps[(batch.episodes == e) & kept]
        offset = steps[0]
        assert 0 <= offset < 10 and np.array_equal(steps, np.arange(offset, length, 10))
    assert kept[batch.episodes < 2].sum() == 100  # 50 of each 500
    # The offsets are uniform over 0..9: 2,000 episodes, each offset about 200 times.
    many = _batch([20] * 2000)
    first = many.steps[subsample_steps(many, 10, np.random.default_rng(1)) & (many.steps < 10)]
    counts = np.bincount(first, minlength=10)
    assert np.all(np.abs(counts - 200) < 5 * np.sqrt(2000 * 0.1 * 0.9))
    # steps_of keeps the chosen steps and every episode's own fields.
    part = batch.steps_of(kept)
    assert len(part.labels) == kept.sum() and np.array_equal(part.lengths, batch.lengths)


class _Constant:
    """A learner that predicts a fixed action (for hand-computed errors)."""

    def __init__(self, action):
        self.action = np.asarray(action, float)

    def fit(self, X, y):
        return self

    def predict(self, X):
        return np.tile(self.action, (len(X), 1))


def test_sigma_from_the_held_out_steps_by_hand():
    from dartil.loop import Loop
    from dartil.loop_state import Carried

    loop = Loop.__new__(Loop)
    loop.carried = Carried(fitted=_Constant([1.0, 0.0]))
    loop.task = type("Task", (), {"horizon": 500})()
    # Two demonstrations' held-out steps: labels (1, 2), (1, 0) and (3, 0); errors
    # (0, -2), (0, 0) / (-2, 0). Per demonstration (1/T_c) sum e e^T, then their mean.
    loop.carried.held_out = [
        (np.zeros((9, 3)), np.zeros((9, 2))),  # older than the window of 2: not read
        (np.zeros((2, 3)), np.array([[1.0, 2.0], [1.0, 0.0]])),
        (np.zeros((1, 3)), np.array([[3.0, 0.0]])),
    ]
    estimate = loop.held_out_estimate(2)
    first = np.array([[0.0, 0.0], [0.0, 4.0]]) / 2
    second = np.array([[4.0, 0.0], [0.0, 0.0]]) / 1
    np.testing.assert_allclose(estimate.covariance, (first + second) / 2)
    np.testing.assert_allclose(estimate.losses, [4.0, 4.0])
    loop.carried.held_out = []
    with pytest.raises(ValueError, match="subsample="):
        loop.held_out_estimate(5)


def test_daggers_squared_beta_and_dagger_b_acting_learner(make_grid, grid_supervisor):
    from sklearn.svm import LinearSVC

    squared = dartil.DAgger(0.5, beta_schedule="squared")
    assert [squared.behavior(n, None).beta for n in range(5)] == [
        1.0,
        0.5,
        0.25,
        0.0625,
        0.0625**2,
    ]
    b = dartil.DAgger(0.5, beta_schedule="squared", actor_updates=[1, 3])
    # The fit after n acts from n + 1 when n + 1 is an update (and after iteration 0).
    assert [b.updates_actor(n) for n in range(5)] == [True, False, True, False, False]
    actors = []

    class Recorded(LinearSVC):
        def predict(self, X):
            actors.append(self.fitted_at_)
            return super().predict(X)

    fits = iter(range(100))

    class Counted(Recorded):
        def fit(self, X, y):
            self.fitted_at_ = next(fits)
            return super().fit(X, y)

    served = []  # per iteration, the fits that predicted in it

    def snapshot(record, times):
        served.append(set(actors))
        actors.clear()

    run = dartil.train(
        make_grid,
        grid_supervisor,
        Counted(),
        b,
        iterations=5,
        batch_size=2,
        eval_rollouts=1,
        tabulate=False,
        seed=1,
        callbacks=[snapshot],
    )
    assert run.learner.fitted_at_ == 5  # every iteration is fit (and evaluated) as usual
    # In iteration n the evaluation asks fit n; the training rollouts ask the acting
    # learner: fit 0 in iterations 1 and 2, fit 2 (the data before iteration 3) after.
    assert served == [{0}, {0, 1}, {0, 2}, {2, 3}, {2, 4}, {2, 5}]
    with pytest.raises(ValueError, match="beta_schedule must be one of"):
        dartil.DAgger(0.5, beta_schedule="cubic")
    with pytest.raises(ValueError, match="actor_updates must be non-negative"):
        dartil.DAgger(actor_updates=[-1])


def test_dart_updates_only_at_its_schedule():
    dart = dartil.DART(covariance0=0.0, estimate_on="held-out", updates=[1, 7])
    assert [n for n in range(20) if dart.estimates_after(n)] == [0, 6]
    with pytest.raises(ValueError, match="estimate_on must be one of"):
        dartil.DART(estimate_on="nowhere")


def _expert(observations=3, actions=2) -> ExpertPolicy:
    rng = np.random.default_rng(0)
    return ExpertPolicy(
        (rng.normal(size=(4, observations)), rng.normal(size=(actions, 4))),
        (rng.normal(size=4), rng.normal(size=actions)),
        "tanh",
        rng.normal(size=observations),
        rng.random(observations) + 0.5,
        10.0,
        1e-8,
        -np.ones(actions),
        np.ones(actions),
    )


def test_an_expert_card_round_trip_and_its_refusals(tmp_path):
    expert = _expert()
    expert.save(tmp_path / "e", {"env": "Toy-v0", "algorithm": "TRPO", "steps": 7})
    loaded = load_expert(tmp_path / "e")
    x = np.random.default_rng(1).normal(size=(50, 3))
    np.testing.assert_array_equal(loaded.predict(x), expert.predict(x))
    assert loaded.card["env"] == "Toy-v0" and loaded.card["steps"] == 7
    # By hand: clip((x - mean) / sqrt(var + eps)), tanh layer, linear head, clipped.
    z = np.clip((x - expert.obs_mean) / np.sqrt(expert.obs_var + 1e-8), -10, 10)
    by_hand = np.clip(
        np.tanh(z @ expert.weights[0].T + expert.biases[0]) @ expert.weights[1].T
        + expert.biases[1],
        -1,
        1,
    )
    np.testing.assert_allclose(loaded.predict(x), by_hand)
    # A flipped byte is refused, naming the file.
    path = tmp_path / "e" / "policy.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ExpertCardError, match=r"policy\.npz does not match the checksum"):
        load_expert(tmp_path / "e")
    (tmp_path / "e" / "card.json").write_text("{not json")
    with pytest.raises(ExpertCardError, match="not a readable expert card"):
        load_expert(tmp_path / "e")
    with pytest.raises(ExpertCardError, match="neither a shipped one"):
        load_expert("Nowhere-v0")
    # An expert of another env is refused with both shapes named.
    env = gym.make("Hopper-v5")
    with pytest.raises(ExpertCardError, match=r"observations \(3,\).*\(11,\)"):
        expert.check_env(env)


@pytest.mark.slow
def test_expert_train_and_reproduce_mujoco_end_to_end(tmp_path):
    out = tmp_path / "hopper"
    trained = run_cli(
        [
            DARTIL,
            "expert",
            "train",
            "Hopper-v5",
            "--out",
            str(out),
            "--steps",
            "2048",
            "--checkpoint-every",
            "1024",
            "--no-progress",
        ],
        timeout=600,
    )
    assert trained.returncode == 0, trained.stderr
    assert "return at T = 1000" in trained.stdout and "rl-baselines3-zoo" in trained.stdout
    card = json.loads((out / "card.json").read_text())
    assert card["env"] == "Hopper-v5" and card["steps"] == 2048 and card["algorithm"] == "TRPO"
    assert {"return_T1000", "return_T500", "versions", "training_seconds"} <= set(card)
    evaluated = run_cli([DARTIL, "expert", "eval", str(out), "--episodes", "2"], timeout=300)
    assert evaluated.returncode == 0 and "over 2 episodes of T = 1000" in evaluated.stdout
    spec = figure_spec("mujoco", "quick", tasks=("Hopper-v5",))
    panel = spec.panels[0]
    import dataclasses

    panel = dataclasses.replace(panel, iterations=2, supervisor_options={"expert": str(out)})
    spec = dataclasses.replace(spec, panels=(panel,), environments=1)
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec.to_dict()))
    assert FigureSpec.from_dict(json.loads(path.read_text())) == spec
    result = run_cli([DARTIL, "reproduce", str(path), "--out", str(tmp_path / "runs")], timeout=900)
    assert result.returncode == 0, result.stderr
    import pandas as pd

    frame = pd.read_csv(tmp_path / "runs" / "mujoco" / "results.csv")
    assert set(frame["method"]) == {"BC", "DAgger", "DAgger-B", "DART", "Isotropic"}
    assert frame["samples"].max() <= 3 * 50 and (frame["seconds"] > 0).all()
    assert frame["behaviour_return"].notna().all()


def test_the_mujoco_claims_by_hand():
    import pandas as pd

    from dartil.experiments.claims import claims

    spec = figure_spec("mujoco", "quick", tasks=("Hopper-v5",))
    lines = (
        ("BC", 0.2, 100.0),
        ("DAgger", 0.9, 20.0),
        ("DAgger-B", 0.8, 30.0),
        ("DART", 0.85, 95.0),
        ("Isotropic", 0.3, 50.0),
    )
    rows = claim_rows(lines, noisy_from=1)
    found = {
        c.claim.split(":")[1].strip()[:12]: c.measured for c in claims(pd.DataFrame(rows), spec)
    }
    # Finals: DART (0.85, 0.95): 0.90 +- 0.05; BC (0.2, 0.3): 0.25 +- 0.05.
    assert (
        "DART 0.90 +- 0.05" in found["DART about m"] and "BC 0.25 +- 0.05" in found["DART about m"]
    )
    # Final J/T: DART (0.15, 0.05): 0.10 +- 0.05; BC (0.8, 0.7): 0.75 +- 0.05.
    assert (
        "DART 0.10 +- 0.05" in found["the learner'"] and "BC 0.75 +- 0.05" in found["the learner'"]
    )
    # DART's noisy supervisor after its first update earns 95 of 100: -5%; DAgger's 20: -80%.
    assert found["the behaviou"] == "DART -5.00 +- 0.00%; DAgger -80.00 +- 0.00%"
    # Seconds per trial: 3 iterations of 2 s and of 3 s, a mean of 7.5 s.
    assert "DART 8 s" in found["wall time pe"]


def test_the_mujoco_extra_missing_is_one_line_naming_it(monkeypatch):
    import sys

    from dartil.envs.mujoco import make_mujoco

    monkeypatch.setitem(sys.modules, "mujoco", None)  # (import mujoco then fails)
    with pytest.raises(ImportError, match=r"pip install 'dartil\[mujoco\]'"):
        make_mujoco("Hopper-v5")
    from dartil.experts.training import train_expert

    with pytest.raises(ImportError, match=r"dartil\[mujoco\]"):
        train_expert("Hopper-v5", "/nonexistent", steps=1)


def test_the_shipped_expert_as_a_named_supervisor():
    from functools import partial

    from sklearn.linear_model import Ridge

    from dartil.supervisors import make_supervisor

    make = partial(gym.make, "Hopper-v5", max_episode_steps=50)
    expert = make_supervisor("expert", make)  # (--supervisor expert)
    assert expert.card["env"] == "Hopper-v5"
    run = dartil.train(
        make, expert, Ridge(), dartil.DART(), iterations=1, batch_size=1, eval_rollouts=1
    )
    assert run.history[-1].demonstrations == 2
    with pytest.raises(ValueError, match="no expert 'Pendulum-v1'"):
        make_supervisor("expert", partial(gym.make, "Pendulum-v1"))


def test_an_expert_for_any_env_at_an_algorithms_defaults(tmp_path):
    """`dartil expert train ENV --algorithm ...` for an env dartil has no recipe for: the
    card says whose settings, its return is at the env's own horizon, and the exported
    policy acts as the SB3 model does (SAC's squashed actor too)."""
    from dartil.experts.recipes import recipe

    with pytest.raises(ValueError, match="give an algorithm"):
        recipe("InvertedPendulum-v5")
    with pytest.raises(ValueError, match="algorithm must be one of"):
        recipe("Pendulum-v1", "dqn")
    assert recipe("Hopper-v5", "trpo") is recipe("Hopper-v5")
    # rl-baselines3-zoo's tuned settings where it has them, said on the card's line:
    zoo = recipe("Pendulum-v1")
    assert zoo is recipe("Pendulum-v1", "sac") and zoo.algorithm == "SAC"
    assert zoo.steps == 20_000 and zoo.hyperparameters == {"learning_rate": 1e-3}
    assert "rl-baselines3-zoo's tuned settings for SAC on Pendulum-v1" in zoo.settings_from
    assert recipe("Swimmer-v5", "sac").hyperparameters["gamma"] == 0.9999
    assert recipe("Hopper-v5", "sac").settings_from.endswith("Hopper-v3 (hyperparams/sac.yml)")
    from dartil.experts.training import _settings_from

    # The card names rl-baselines3-zoo's file once (Humanoid's SAC card said it twice):
    assert _settings_from(recipe("Humanoid-v5")).count("hyperparams/sac.yml") == 1
    assert _settings_from(recipe("Hopper-v5")).endswith("MuJoCo settings (hyperparams/trpo.yml)")
    out = tmp_path / "pendulum"
    trained = run_cli(
        [DARTIL, "expert", "train", "Pendulum-v1", "--algorithm", "ppo", "--steps", "256",
         "--out", out, "--no-progress"],
        timeout=600,
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    card = json.loads((out / "card.json").read_text())
    assert card["algorithm"] == "PPO" and "default settings for PPO" in card["settings_from"]
    assert "return_T200" in card and "return_T1000" not in card  # Pendulum's T = 200
    assert "mujoco" not in card["versions"]
    evaluated = run_cli([DARTIL, "expert", "eval", out, "--horizon", "200", "--episodes", "2"])
    assert evaluated.returncode == 0, evaluated.stderr
    # PPO keeps its training noise: the expert under it, beside its noise-free return.
    noisy = run_cli(
        [DARTIL, "expert", "eval", out, "--horizon", "50", "--episodes", "2", "--noise",
         "training", "--raw-actions"],
    )  # fmt: skip
    assert noisy.returncode == 0, noisy.stderr
    trace = float(np.trace(load_expert(out).training_covariance()))
    assert f"its training noise, tr Sigma {trace:.3g})" in noisy.stdout
    assert "without noise on the same episodes" in noisy.stdout


@pytest.mark.parametrize("name", ["SAC", "TD3", "PPO"])
def test_an_exported_actor_acts_as_its_model(name, tmp_path):
    import stable_baselines3
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from dartil.experts.training import export_policy

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = getattr(stable_baselines3, name)("MlpPolicy", venv, seed=0, device="cpu")
    venv.obs_rms.mean[:], venv.obs_rms.var[:] = [0.1, -0.2, 0.3], [0.5, 2.0, 4.0]
    policy = export_policy(model, venv)
    observations = np.random.default_rng(0).uniform(-1, 1, (16, 3))
    expected, _ = model.predict(venv.normalize_obs(observations), deterministic=True)
    np.testing.assert_allclose(policy.predict(observations), expected, atol=1e-5)
    assert policy.squash == (name != "PPO")
    # The training noise: PPO's state-independent log_std, kept; SAC's is
    # state-dependent and TD3 has none.
    if name == "PPO":
        model.policy.log_std.data[:] = torch_tensor([-0.7])
        policy = export_policy(model, venv)
        np.testing.assert_allclose(policy.log_std, [-0.7], atol=1e-7)
        np.testing.assert_allclose(policy.training_covariance(), [[np.exp(-1.4)]], atol=1e-7)
    else:
        assert policy.log_std is None
        with pytest.raises(ExpertCardError, match="keeps no training noise"):
            policy.training_covariance()
    policy.save(tmp_path / "expert", {"env": "Pendulum-v1"})
    loaded = ExpertPolicy.load(tmp_path / "expert")
    np.testing.assert_array_equal(loaded.predict(observations), policy.predict(observations))
    if name == "PPO":
        np.testing.assert_array_equal(loaded.log_std, policy.log_std)


def torch_tensor(values):
    import torch

    return torch.tensor(values)
