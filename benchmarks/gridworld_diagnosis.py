"""Why the LinearSVC figures differ from the paper: what a linear policy can represent.

    python benchmarks/gridworld_diagnosis.py [--layouts 50]

For each Grid World it fits the learner on 41 demonstrations of the supervisor (what
behaviour cloning sees after two batches of 20) and reports
  * its error on the supervisor's own distribution (the paper's "test error": 0.2 for
    its LinearSVC, 0.04 for its tree);
  * whether it takes the supervisor's action at the goal: it must, to stay there (the
    goal pays +10 per step; stepping off and back earns about half);
  * its surrogate loss J/T on its own rollouts, and its normalised reward.
"""

from __future__ import annotations

import argparse

import numpy as np

import dartil
from dartil.experiments.domains import DOMAINS
from dartil.learners import named_learner


def gridworld_setting(layout: int):
    setting = DOMAINS["gridworld"].setting(layout)
    return setting.make_env, setting.supervisor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", type=int, default=50)
    args = parser.parse_args()
    for learner in ("linear-svc", "tree"):
        error, at_goal, own_loss, reward = [], [], [], []
        for layout in range(args.layouts):
            make_env, supervisor = gridworld_setting(layout)
            run = dartil.train(
                make_env,
                supervisor,
                named_learner(learner),
                dartil.BehaviorCloning(),
                iterations=2,
                batch_size=20,
            )
            data = run.data
            error.append(np.mean(run.learner.predict(data.observations) != data.labels))
            env = make_env().unwrapped
            goal = env.state_index(*env.goal)
            at_goal.append(run.learner.predict([env.goal])[0] == supervisor.policy[goal])
            own_loss.append(run.history[-1].surrogate_loss_rate)
            reward.append(run.history[-1].normalized_reward)
        print(
            f"{learner}: error on the supervisor's distribution {np.mean(error):.2f}; "
            f"the supervisor's action at the goal in {np.mean(at_goal):.0%} of layouts; "
            f"J/T on its own rollouts {np.mean(own_loss):.2f}; "
            f"normalised reward {np.mean(reward):.2f}"
        )


if __name__ == "__main__":
    main()
