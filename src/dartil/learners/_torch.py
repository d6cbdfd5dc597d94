"""What dartil's PyTorch estimators share: the device, seeded SGD-style fitting over
minibatches gathered on demand, batch-independent predictions, and CPU pickling.

Subclasses say how to build the network (:meth:`TorchEstimator._network`), how to turn
rows of X into a device tensor (:meth:`TorchEstimator._batch`), and the loss.
"""

from __future__ import annotations

import copy
import hashlib

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.utils import check_random_state

from dartil.freed_memory import keep_freed_memory
from dartil.learners.progress import current_fit_progress, warn_unrestorable
from dartil.row_sample import spaced_rows
from dartil.validation import positive_int

__all__ = ["PRECISIONS", "TorchEstimator", "torch_module"]

#: The arithmetic a torch learner computes in: fp32, or bf16 with fp32 accumulation
#: (``torch.autocast``; on these CPUs AMX bf16 tiles), master weights kept in fp32.
PRECISIONS = ("fp32", "bf16")


def torch_module():
    """``torch``, or an ImportError saying how to install it."""
    try:
        import torch
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "dartil's torch learners need PyTorch: pip install 'dartil[torch]' (or torch>=2.2)"
        ) from None
    return torch


class TorchEstimator(BaseEstimator):
    """Base class of :class:`CNNClassifier` and :class:`TorchMLPRegressor` (not for direct use).

    On the CPU the same ``random_state`` gives the same fit at the same number of PyTorch
    threads (different thread counts can change the last bits of a sum). Predictions are
    made in fixed-size chunks of :attr:`predict_chunk` rows, the last one padded, so a
    row's prediction does not depend on the rows it is predicted with (on how episodes
    are split across workers, or on how many are still running). The chunk is small since
    a lockstep rollout asks for one row per running episode, and padding costs compute.
    Pickling moves the weights to the CPU, so a model fitted on a GPU loads on a worker
    without one.
    """

    #: Hyperparameters that must be positive integers.
    _positive_integers: tuple[str, ...] = ("epochs", "batch_size")
    #: Rows per prediction chunk.
    predict_chunk: int = 32

    def _device(self):
        torch = torch_module()
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {self.device!r}")
        return torch.device(self.device)

    def _check_hyperparameters(self) -> None:
        for name in self._positive_integers:
            positive_int(name, getattr(self, name))

    def _check_options(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.early_stopping and not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(
                f"validation_fraction must be in (0, 1), got {self.validation_fraction!r}"
            )
        positive_int("n_iter_no_change", self.n_iter_no_change)

    def _autocast(self):
        """bf16 with fp32 accumulation (AMX tiles where the CPU has them), or a no-op."""
        torch = torch_module()
        enabled = self.precision == "bf16"
        return torch.autocast(self.device_.type, dtype=torch.bfloat16, enabled=enabled)

    def _fit_network(self, X, targets, make_network, loss_function, optimizer_factory, warm):
        """Build the network under the fit's seed (or, with ``warm``, continue from the
        previous fit's) and train it for ``epochs`` epochs, or until the held-out loss
        stops falling (``early_stopping``).

        ``targets`` is a tensor on the device, one row per row of ``X``; minibatches of X
        are gathered with :meth:`_batch`, in a seeded random order each epoch.
        """
        torch = torch_module()
        self._check_options()
        keep_freed_memory()  # large tensors reused, not faulted in again each step
        rng = check_random_state(self.random_state)
        seed = int(rng.integers(2**31)) if hasattr(rng, "integers") else int(rng.randint(2**31))
        progress = current_fit_progress()  # inside a checkpointed run's fit, else None
        first = None  # (the warm start's weights, kept should the saved progress not load)
        if warm and progress is not None:
            first = {k: v.detach().clone() for k, v in self.network_.state_dict().items()}

        def begin():
            """The fit's objects at its first epoch."""
            if warm:
                network = self.network_
            else:
                devices = [self.device_.index or 0] if self.device_.type == "cuda" else []
                with torch.random.fork_rng(devices=devices):
                    torch.manual_seed(seed)
                    network = make_network().to(self.device_)
            stopper = _EarlyStopping(self.n_iter_no_change) if held_out is not None else None
            optimizer = optimizer_factory(network.parameters())
            return network, optimizer, np.random.default_rng(seed), stopper

        rows, held_out = self._split(len(X), seed)
        network, optimizer, order, stopper = begin()
        done, fingerprint = 0, None
        if progress is not None:
            fingerprint = self._fingerprint(X, targets, seed, network if warm else None)
            objects = (network, optimizer, order, stopper)
            done, objects = self._resumed(progress.load(fingerprint), objects, begin, first)
            network, optimizer, order, stopper = objects
        network.train()
        for epoch in range(done, self.epochs):
            permutation = order.permutation(len(X)) if rows is None else order.permutation(rows)
            total = self._epoch(network, optimizer, X, targets, permutation, loss_function)
            done = epoch + 1
            if self.verbose:
                print(f"epoch {epoch + 1}/{self.epochs}: loss {total / len(permutation):.4f}")
            if stopper is not None:
                network.eval()
                loss = self._held_out_loss(network, X, targets, held_out, loss_function)
                network.train()
                if stopper.stop(loss, network):
                    break
            # The last epoch is always kept: a stop before the iteration's own save (its
            # evaluation, say) then costs no epoch of the fit.
            if progress is not None and (done == self.epochs or progress.due()):
                progress.save(
                    fingerprint, done, _progress(done, network, optimizer, order, stopper)
                )
        if stopper is not None:
            network.load_state_dict(stopper.best_state)
        self.n_epochs_ = done
        network.eval()
        self.network_ = network

    def _resumed(self, saved, objects: tuple, begin, first) -> tuple[int, tuple]:
        """(epochs done, the fit's objects) after restoring ``saved`` progress into
        ``objects``; where it cannot be restored (saved by another torch, say), a warning
        and the fit's objects afresh (the warm start's weights ``first`` put back)."""
        try:
            return (0 if saved is None else _restore(saved[1], *objects)), objects
        except Exception as error:
            warn_unrestorable(error, "epoch", stacklevel=4)
            if first is not None:
                self.network_.load_state_dict(first)
            return 0, begin()

    def _epoch(self, network, optimizer, X, targets, permutation, loss_function) -> float:
        """One pass over the rows ``permutation``, in minibatches; the summed loss."""
        total = 0.0
        for start in range(0, len(permutation), self.batch_size):
            index = permutation[start : start + self.batch_size]
            optimizer.zero_grad()
            with self._autocast():
                loss = loss_function(network(self._batch(X, index)), targets[index])
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(index)
        return total

    def _fingerprint(self, X, targets, seed: int, start_network=None) -> str:
        """Which fit this is, for its saved progress: the learner's parameters and seed,
        the data's shape, its labels and 16 of its rows, and (warm) the first weights."""
        digest = hashlib.sha256()
        parameters = sorted(self.get_params(deep=False).items())
        digest.update(repr((type(self).__name__, parameters, seed, X.shape, str(X.dtype))).encode())
        digest.update(targets.detach().cpu().numpy().tobytes())
        digest.update(np.ascontiguousarray(X[spaced_rows(len(X), 16)]).tobytes())
        if start_network is not None:
            for value in start_network.state_dict().values():
                digest.update(value.detach().cpu().numpy().tobytes())
        return digest.hexdigest()

    def _split(self, n: int, seed: int):
        """(training rows, held-out rows) for early stopping; (None, None) without it."""
        if not self.early_stopping or n < 2:
            return None, None
        shuffled = np.random.default_rng([seed, 1]).permutation(n)
        cut = min(n - 1, max(1, round(n * self.validation_fraction)))
        return np.sort(shuffled[cut:]), np.sort(shuffled[:cut])

    def _held_out_loss(self, network, X, targets, rows, loss_function) -> float:
        torch = torch_module()
        total = 0.0
        with torch.no_grad(), self._autocast():
            for start in range(0, len(rows), self.batch_size):
                index = rows[start : start + self.batch_size]
                loss = loss_function(network(self._batch(X, index)), targets[index])
                total += float(loss) * len(index)
        return total / len(rows)

    def _outputs(self, X, width: int):
        """The network's outputs for every row of X, in fixed-size padded minibatches."""
        torch = torch_module()
        keep_freed_memory()
        size, outputs = self.predict_chunk, []
        with torch.no_grad():
            for start in range(0, len(X), size):
                index = np.arange(start, min(start + size, len(X)))
                padded = np.concatenate([index, np.full(size - len(index), index[-1])])
                with self._autocast():
                    logits = self.network_(self._batch(X, padded))
                outputs.append(logits.float()[: len(index)])
        return torch.cat(outputs) if outputs else torch.empty((0, width))

    def __getstate__(self):
        # Pickle the weights on the CPU, so that workers without a GPU can load them.
        state = self.__dict__.copy()
        if "network_" in state:
            network = state["network_"]
            on_cpu = all(p.device.type == "cpu" for p in network.parameters())
            # Module.to moves in place: a copy goes to the CPU, the model keeps its device.
            state["network_"] = network if on_cpu else copy.deepcopy(network).to("cpu")
            state["device_"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if "network_" in state:
            self.device_ = self._device()
            self.network_ = self.network_.to(self.device_)


def _progress(epochs: int, network, optimizer, order, stopper) -> dict:
    """What a fit needs to go on after ``epochs`` epochs (:class:`FitProgress`)."""
    state = {
        "epochs": epochs,
        "network": network.state_dict(),
        "optimizer": optimizer.state_dict(),
        "order": order.bit_generator.state,
    }
    if stopper is not None:
        state["stopper"] = {
            "best": stopper.best,
            "waited": stopper.waited,
            "state": stopper.best_state,
        }
    return state


def load_momentum(optimizer, saved: dict) -> None:
    """Put a saved optimizer state's momentum buffers into ``optimizer``; the
    hyperparameters (and device flags such as fused) stay this fit's own, as built now."""
    groups = optimizer.state_dict()["param_groups"]
    optimizer.load_state_dict({"state": saved["state"], "param_groups": groups})


def _restore(state: dict, network, optimizer, order, stopper) -> int:
    """Set a fit's objects to the saved ``state``; the epochs it had done."""
    network.load_state_dict(state["network"])
    load_momentum(optimizer, state["optimizer"])
    order.bit_generator.state = state["order"]
    if stopper is not None:
        saved = state["stopper"]
        stopper.best, stopper.waited, stopper.best_state = (
            saved["best"],
            saved["waited"],
            saved["state"],
        )
    return int(state["epochs"])


class _EarlyStopping:
    """Stops after ``patience`` epochs without a lower held-out loss; keeps the best weights."""

    def __init__(self, patience: int) -> None:
        self.patience, self.best, self.waited, self.best_state = patience, np.inf, 0, None

    def stop(self, loss: float, network) -> bool:
        if loss < self.best:
            self.best, self.waited = loss, 0
            self.best_state = {k: v.detach().clone() for k, v in network.state_dict().items()}
            return False
        self.waited += 1
        return self.waited >= self.patience
