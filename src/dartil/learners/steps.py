"""The authors' step-counted CNN fit (mdlaskey/DeepLfD, branch ray_int, 8db7b4b):
``max_steps`` SGD steps of minibatches drawn uniformly over trajectories, then over their
states, stopped early once an accuracy passes a threshold.

``tensornet.py:101-128``: at each step i a training batch is drawn; every 10 steps its
accuracy is measured (before the step), every 20 the accuracy of a batch of 50 held-out
rows; after the step, the fit stops once the last training accuracy exceeds 0.95 or the
last held-out one exceeds 0.90. ``deep_learner.py:141-155`` draws each row as a random
trajectory, then a random state of it; ``learner.py:31`` holds out 10% of the
trajectories.

Inside a checkpointed run (:func:`dartil.learners.progress.current_fit_progress`) the
fit saves its progress every ``Checkpoint.fit_every`` seconds and after its last step:
the weights, SGD's momentum, the state of the generator that draws the batches, the step
and the accuracies last measured. A resumed fit redraws the split (seeded: the same),
restores that state and goes on from the next step, to the uninterrupted fit's weights.
"""

from __future__ import annotations

import copy
import hashlib

import numpy as np

from dartil.learners._torch import load_momentum, torch_module

__all__ = ["fit_by_steps", "trajectory_sampler"]

#: How often the authors measure the training batch's and the held-out batch's accuracy.
_TRAIN_EVERY, _HELD_OUT_EVERY = 10, 20


def trajectory_sampler(groups: np.ndarray, rows: np.ndarray, rng: np.random.Generator):
    """A function ``draw(n)``: n of ``rows``, each a uniformly random trajectory (group),
    then a uniformly random row of it."""
    labels, inverse = np.unique(groups[rows], return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    members = rows[order]
    starts = np.searchsorted(inverse[order], np.arange(len(labels)))
    sizes = np.diff(np.append(starts, len(members)))

    def draw(n: int) -> np.ndarray:
        chosen = rng.integers(0, len(labels), n)
        return members[starts[chosen] + (rng.random(n) * sizes[chosen]).astype(np.int64)]

    return draw


def _split(groups: np.ndarray, fraction: float, rng: np.random.Generator):
    """(training rows, held-out rows): ``fraction`` of the trajectories held out (at least
    one where there are two or more; none with a single trajectory)."""
    labels = np.unique(groups)
    if len(labels) < 2:
        return np.arange(len(groups)), None
    cut = min(len(labels) - 1, max(1, round(len(labels) * fraction)))
    held = np.isin(groups, rng.permutation(labels)[:cut])
    return np.flatnonzero(~held), np.flatnonzero(held)


def fit_by_steps(estimator, images, targets: np.ndarray, groups, warm: bool) -> None:
    """Fit ``estimator.network_`` (a :class:`~dartil.learners.cnn.CNNClassifier`) by the
    authors' rule; sets ``n_steps_`` (the steps taken) and the held-out and training
    accuracies last measured (``held_out_accuracy_``, ``train_accuracy_``)."""
    torch = torch_module()
    from dartil.learners.network import image_shape as _image_shape
    from dartil.learners.network import sgd as _sgd

    seed = int(np.random.default_rng(estimator.random_state).integers(2**31))
    rng = np.random.default_rng(seed)
    groups = np.arange(len(targets)) if groups is None else np.asarray(groups)
    if len(groups) != len(targets):
        raise ValueError(f"groups has {len(groups)} ids for {len(targets)} rows")
    rows, held_out = _split(groups, estimator.validation_fraction, rng)
    if warm:
        network = estimator.network_
    else:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            network = estimator._network(*_image_shape(images), len(estimator.classes_))
        network = network.to(estimator.device_)
    optimizer = _sgd(network.parameters(), estimator.learning_rate, estimator.momentum)
    loss_function = estimator._loss(targets)
    labels = torch.from_numpy(targets.astype(np.int64)).to(estimator.device_)
    draw = trajectory_sampler(groups, rows, rng)
    held_draw = trajectory_sampler(groups, held_out, rng) if held_out is not None else None
    stop_held, stop_train = estimator.stop_accuracy or (np.inf, np.inf)
    fit = _Steps(network, optimizer, rng)
    saved = _Saved.of(estimator, images, labels, groups, seed, fit, warm)
    network.train()
    while fit.step < estimator.max_steps and not fit.stopped:
        fit.step += 1
        index = draw(estimator.batch_size)
        with estimator._autocast():
            outputs = network(estimator._batch(images, index))
            loss = loss_function(outputs, labels[index])
        if (fit.step - 1) % _TRAIN_EVERY == 0:
            fit.train_accuracy = _accuracy(outputs, labels[index])
        if held_draw is not None and (fit.step - 1) % _HELD_OUT_EVERY == 0:
            fit.held_accuracy = _held_out_accuracy(estimator, network, images, labels, held_draw)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        fit.stopped = fit.train_accuracy > stop_train or fit.held_accuracy > stop_held
        saved.keep(fit, last=fit.stopped or fit.step == estimator.max_steps)
    network.eval()
    estimator.network_ = network
    estimator.n_steps_ = fit.step
    estimator.train_accuracy_, estimator.held_out_accuracy_ = fit.train_accuracy, fit.held_accuracy


class _Steps:
    """A step-counted fit's objects and where it stands (what its progress saves)."""

    def __init__(self, network, optimizer, rng: np.random.Generator) -> None:
        self.network, self.optimizer, self.rng = network, optimizer, rng
        self.step, self.stopped = 0, False
        self.train_accuracy = self.held_accuracy = 0.0

    def state(self) -> dict:
        return {
            "steps": self.step,
            "stopped": self.stopped,
            "network": self.network.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "draws": self.rng.bit_generator.state,
            "accuracies": (self.train_accuracy, self.held_accuracy),
        }

    def restore(self, state: dict) -> None:
        self.network.load_state_dict(state["network"])
        load_momentum(self.optimizer, state["optimizer"])
        self.rng.bit_generator.state = state["draws"]
        self.step, self.stopped = int(state["steps"]), bool(state["stopped"])
        self.train_accuracy, self.held_accuracy = map(float, state["accuracies"])


class _Saved:
    """The fit's saved progress (a :class:`dartil.checkpoint.FitProgress`), or nothing
    outside a checkpointed run."""

    def __init__(self, progress, fingerprint: str | None) -> None:
        self.progress, self.fingerprint = progress, fingerprint

    @classmethod
    def of(cls, estimator, images, labels, groups, seed: int, fit: _Steps, warm: bool):
        """Where ``fit`` keeps its progress; restores what was saved for this same fit
        (on a state that cannot be restored, a warning, and the fit from its start)."""
        from dartil.learners.progress import current_fit_progress, warn_unrestorable

        progress = current_fit_progress()
        if progress is None:
            return cls(None, None)
        digest = hashlib.sha256(b"steps")
        digest.update(
            estimator._fingerprint(images, labels, seed, fit.network if warm else None).encode()
        )
        digest.update(np.ascontiguousarray(groups).tobytes())
        saved = cls(progress, digest.hexdigest())
        found = progress.load(saved.fingerprint)
        if found is not None:
            first = copy.deepcopy(fit.state())
            try:
                fit.restore(found[1])
            except Exception as error:
                warn_unrestorable(error, "step", stacklevel=3)
                fit.restore(first)
        return saved

    def keep(self, fit: _Steps, last: bool) -> None:
        """Save ``fit`` where a save is due, and always after its last step (kept until
        the iteration's state is saved: a stop after the fit then costs no step)."""
        if self.progress is not None and (last or self.progress.due()):
            self.progress.save(self.fingerprint, fit.step, fit.state(), unit="steps")


def _accuracy(outputs, labels) -> float:
    return float((outputs.detach().argmax(dim=1) == labels).float().mean())


def _held_out_accuracy(estimator, network, images, labels, draw) -> float:
    torch = torch_module()
    index = draw(estimator.held_out_batch)
    network.eval()
    with torch.no_grad(), estimator._autocast():
        accuracy = _accuracy(network(estimator._batch(images, index)), labels[index])
    network.train()
    return accuracy
