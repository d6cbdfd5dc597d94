"""The authors' MuJoCo action convention (issue 43): the supervisor's raw action is the
label, the noise is added to it, and only what reaches the env is clamped; the learner's
raw action is what J compares, clamped when it acts. Checked by hand on a point mass whose
supervisor saturates, then on the shipped Hopper expert."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from sklearn.linear_model import Ridge
from tests.forked_cli import DARTIL, run_cli
from tests.test_continuous import PointMass

import dartil
from dartil.experiments.cells import spec_digest
from dartil.experiments.specs import figure_spec
from dartil.methods import Behavior
from dartil.noise import Gaussian
from dartil.rollout import Purpose, RolloutRequest, collect, episode_seeds
from dartil.supervisors import as_supervisor, unclipped


def raw_homing(observations, envs):
    """Steer to the origin with gain 4: far from it, beyond the bounds [-1, 1]."""
    return -4.0 * np.asarray(observations, dtype=float)


class Shifted:
    """A 'learner' predicting the raw supervisor's action plus 0.5, unclipped."""

    def fit(self, X, y):
        return self

    def predict(self, X):
        return raw_homing(X, None) + 0.5


def _first_steps(behavior, raw, learner=None, count=6):
    envs = [PointMass() for _ in range(count)]
    request = RolloutRequest(
        episode_seeds(3, 1, Purpose.TRAIN, count),
        behavior,
        20,
        envs[0].action_space,
        learner=learner,
        raw_actions=raw,
        clip_supervisor=not raw,
    )
    batch = collect(envs, as_supervisor(raw_homing), request)
    first = batch.steps == 0
    return batch, batch.labels[first], batch.actions[first]


def test_a_saturated_action_keeps_its_raw_label_and_the_noise_comes_before_the_clamp():
    noisy = Behavior(noise=Gaussian(0.09))
    _, raw_labels, raw_executed = _first_steps(noisy, raw=True)
    _, clipped_labels, clipped_executed = _first_steps(noisy, raw=False)
    # The same episodes' first states: the raw labels are -4 x, many beyond the bounds.
    assert (np.abs(raw_labels) > 1).any()
    np.testing.assert_allclose(clipped_labels, np.clip(raw_labels, -1, 1))
    # Both conventions draw the same noise z at step 0. Where the clipped convention's
    # executed action is strictly inside the bounds, z = executed - clip(label) exactly;
    # the raw convention's executed action must then be clip(label + z).
    inside = np.abs(clipped_executed) < 1 - 1e-6
    assert inside.sum() >= 3
    z = clipped_executed - np.clip(raw_labels, -1, 1)
    expected = np.clip(raw_labels + z, -1, 1)
    np.testing.assert_allclose(raw_executed[inside], expected[inside], atol=1e-6)
    assert np.abs(raw_executed).max() <= 1.0  # what reaches the env is clamped
    # A saturated component (label beyond 1 + 3 sd) stays clamped whatever the noise: the
    # authors' noise mostly disappears in the clamp, where dartil 0.2's moves it inside.
    saturated = raw_labels > 1.9
    assert saturated.any()
    np.testing.assert_array_equal(raw_executed[saturated], 1.0)
    assert (clipped_executed[saturated] < 1.0).any()


def test_the_learner_is_compared_raw_and_acts_clamped():
    batch, labels, executed = _first_steps(Behavior(beta=0.0), raw=True, learner=Shifted())
    np.testing.assert_allclose(executed, np.clip(labels + 0.5, -1, 1), atol=1e-6)
    # J per step is the squared raw error, 2 components of 0.5: 0.5 at every step.
    np.testing.assert_allclose(batch.losses / batch.lengths, 0.5)
    clipped, _, _ = _first_steps(Behavior(beta=0.0), raw=False, learner=Shifted())
    assert (clipped.losses / clipped.lengths < 0.5).all()  # (clipped: smaller errors)


def test_without_noise_the_raw_convention_executes_the_clipped_action():
    _, labels, executed = _first_steps(Behavior(), raw=True)
    np.testing.assert_allclose(executed, np.clip(labels, -1, 1), atol=1e-6)


def _raw_run():
    return dartil.train(
        PointMass, raw_homing, Ridge(), dartil.FixedNoise(covariance=0.04),
        iterations=1, batch_size=3, eval_rollouts=2, raw_actions=True,
    )  # fmt: skip


def test_train_with_raw_actions_keeps_raw_labels_and_clamped_actions():
    run = _raw_run()
    labels, actions = np.asarray(run.data.labels), np.asarray(run.data.actions)
    assert np.abs(labels).max() > 1 and np.abs(actions).max() <= 1
    assert run.about["options"]["raw_actions"] is True
    assert _raw_run().history == run.history  # same seed, same history


def test_raw_actions_refuses_discrete_actions_and_clip_supervisor(make_grid, grid_supervisor):
    with pytest.raises(ValueError, match="raw_actions applies to a continuous action space"):
        dartil.train(
            make_grid, grid_supervisor, Ridge(), dartil.BehaviorCloning(),
            iterations=1, batch_size=1, raw_actions=True,
        )  # fmt: skip
    with pytest.raises(ValueError, match="clip_supervisor would clip them"):
        dartil.train(
            PointMass, raw_homing, Ridge(), dartil.BehaviorCloning(),
            iterations=1, batch_size=1, raw_actions=True, clip_supervisor=True,
        )  # fmt: skip


def test_the_cli_refuses_raw_actions_on_discrete_actions():
    result = run_cli([DARTIL, "train", "--env", "dartil/GridWorld-v0", "--raw-actions"])
    assert result.returncode != 0
    assert "--raw-actions applies to continuous actions" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_authors_mujoco_figures_run_raw_and_the_clipped_ones_keep_their_digests():
    for name in ("mujoco", "mujoco-random"):
        clipped = figure_spec(name, "paper")
        results = Path("docs/results") / name
        committed = json.loads((results / "spec.json").read_text())
        header = (results / "cells" / "p0-m00-e000.csv").read_text().splitlines()[0]
        assert spec_digest(clipped) in header  # the 0.2 cells are this spec's
        assert "raw_actions" not in json.dumps(committed)
        authors = figure_spec(name, "paper", "authors")
        assert authors.run_name == f"{name}-authors"
        assert all(panel.raw_actions for panel in authors.panels)
        assert "surrogate_loss_rate" in authors.metrics  # the loss the paper plots
        assert spec_digest(authors) != spec_digest(clipped)


def test_an_expert_gives_its_raw_mean_unclipped():
    pytest.importorskip("mujoco")
    from dartil.experts import load_expert

    expert = load_expert("Hopper-v5")
    raw = unclipped(expert)
    env = gym.make("Hopper-v5")
    observations = []
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        observations.append(obs)
        obs, _, terminated, truncated, _ = env.step(expert.predict(obs))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    means = raw.predict(np.asarray(observations))
    np.testing.assert_allclose(expert.predict(np.asarray(observations)), np.clip(means, -1, 1))
    assert (np.abs(means) > 1).mean() > 0.05  # Hopper saturates often (31% in issue 43)
    assert unclipped(as_supervisor(raw_homing)).act is not None  # (no hook: itself)


def test_the_shipped_hopper_expert_keeps_its_training_noise():
    """Re-exported from a retrain that gave its weights bit for bit (its card says so):
    TRPO's state-independent log_std, one per action dimension."""
    pytest.importorskip("mujoco")
    from dartil.experts import load_expert

    expert = load_expert("Hopper-v5")
    assert expert.log_std.shape == (3,) and "bit for bit" in expert.card["log_std_from"]
    sigma = expert.training_covariance()
    np.testing.assert_allclose(np.diag(sigma), np.exp(2 * expert.log_std))
    assert 0.2 < np.trace(sigma) < 0.5  # (0.346: above DART's Sigma on Hopper, 0.19-0.24)
    assert load_expert("Walker2d-v5").log_std is None  # (not re-exported: the error says)


def test_the_caps_ablation_changes_one_thing_a_panel_and_its_claims_by_hand():
    import dataclasses

    import pandas as pd
    from tests.claim_rows import claim_rows

    from dartil.experiments.claims import claims

    spec = figure_spec("mujoco-caps", "quick")
    protocol, every, epochs, scaled = spec.panels
    assert all(panel.raw_actions for panel in spec.panels)
    assert [m.label for m in protocol.methods] == ["BC", "DART"]
    assert every.subsample is None and protocol.subsample == 10
    assert every.line("dart").params["estimate_on"] == "extra"  # (no step held out)
    assert epochs.learner_options == {**protocol.learner_options, "epochs": 300}
    assert scaled.learner_options == {**protocol.learner_options, "standardize_targets": True}
    for panel in (epochs, scaled):
        assert dataclasses.replace(panel, name=protocol.name, learner_options={}) == (
            dataclasses.replace(protocol, learner_options={})
        )
    rows = []
    for k, panel in enumerate(spec.panels):  # the protocol 0.5 / 0.6, each change + 0.1 k
        for row in claim_rows((("BC", 0.5 + 0.1 * k, 100.0), ("DART", 0.6, 90.0)), 1):
            rows.append({**row, "panel": panel.name})
    found = [c.measured for c in claims(pd.DataFrame(rows), spec)]
    assert found[0] == "BC 0.55 +- 0.05, DART 0.65 +- 0.05"
    assert found[3] == "BC 0.85 +- 0.05, DART 0.65 +- 0.05"
    # Walker2d's: the same four changes, a figure of its own (Hopper's cells keep theirs).
    walker = figure_spec("mujoco-caps-walker2d", "quick")
    assert [p.name.split(": ")[1] for p in walker.panels] == [
        p.name.split(": ")[1] for p in spec.panels
    ]
    assert {p.env_options["task"] for p in walker.panels} == {"Walker2d-v5"}
    renamed = [
        dataclasses.replace(
            p, name=p.name.replace("Walker2d", "Hopper"), env_options={"task": "Hopper-v5"}
        )
        for p in walker.panels
    ]
    assert renamed == list(spec.panels)
    assert len(claims(pd.DataFrame([{**r, "panel": walker.panels[0].name} for r in rows]), walker))


def test_reproduce_mujoco_under_the_authors_convention_end_to_end(tmp_path):
    """The CLI runs a tiny authors' MuJoCo spec to its table, claims and plot (the loss
    row included: its summary once held the loss column twice; a behaviour claim without
    its lines' iterations says n/a, where it once failed)."""
    pytest.importorskip("mujoco")
    import dataclasses

    from dartil.experiments.specs import FigureSpec

    spec = figure_spec("mujoco", "quick", "authors", tasks=("Hopper-v5",))
    (panel,) = spec.panels
    lines = tuple(m for m in panel.methods if m.label in ("BC", "DART"))
    panel = dataclasses.replace(panel, iterations=1, methods=lines)
    spec = dataclasses.replace(spec, panels=(panel,), environments=1)
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec.to_dict()))
    assert FigureSpec.from_dict(json.loads(path.read_text())) == spec
    done = run_cli([DARTIL, "reproduce", path, "--out", tmp_path / "runs"], timeout=600)
    assert done.returncode == 0, done.stderr
    assert "surrogate" in done.stdout and "DART n/a" in " ".join(done.stdout.split())
    assert (tmp_path / "runs" / "mujoco-authors" / "mujoco.png").stat().st_size > 0
