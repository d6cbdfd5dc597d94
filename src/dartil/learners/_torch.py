"""What dartil's PyTorch estimators share: the device, seeded SGD-style fitting over
minibatches gathered on demand, batch-independent predictions, and CPU pickling.

Subclasses say how to build the network (:meth:`TorchEstimator._network`), how to turn
rows of X into a device tensor (:meth:`TorchEstimator._batch`), and the loss.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.utils import check_random_state

from dartil.validation import positive_int

__all__ = ["TorchEstimator", "torch_module"]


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

    def _fit_network(self, X, targets, make_network, loss_function, optimizer_factory):
        """Build the network under the fit's seed and train it for ``epochs`` epochs.

        ``targets`` is a tensor on the device, one row per row of ``X``; minibatches of X
        are gathered with :meth:`_batch`, in a seeded random order each epoch.
        """
        torch = torch_module()
        rng = check_random_state(self.random_state)
        seed = int(rng.integers(2**31)) if hasattr(rng, "integers") else int(rng.randint(2**31))
        devices = [self.device_.index or 0] if self.device_.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            network = make_network().to(self.device_)
        optimizer = optimizer_factory(network.parameters())
        order = np.random.default_rng(seed)
        network.train()
        for epoch in range(self.epochs):
            total = 0.0
            permutation = order.permutation(len(X))
            for start in range(0, len(X), self.batch_size):
                index = permutation[start : start + self.batch_size]
                optimizer.zero_grad()
                loss = loss_function(network(self._batch(X, index)), targets[index])
                loss.backward()
                optimizer.step()
                total += float(loss.detach()) * len(index)
            if self.verbose:
                print(f"epoch {epoch + 1}/{self.epochs}: loss {total / len(X):.4f}")
        network.eval()
        self.network_ = network

    def _outputs(self, X, width: int):
        """The network's outputs for every row of X, in fixed-size padded minibatches."""
        torch = torch_module()
        size, outputs = self.predict_chunk, []
        with torch.no_grad():
            for start in range(0, len(X), size):
                index = np.arange(start, min(start + size, len(X)))
                padded = np.concatenate([index, np.full(size - len(index), index[-1])])
                outputs.append(self.network_(self._batch(X, padded))[: len(index)])
        return torch.cat(outputs) if outputs else torch.empty((0, width))

    def __getstate__(self):
        # Pickle the weights on the CPU, so that workers without a GPU can load them.
        state = self.__dict__.copy()
        if "network_" in state:
            state["network_"] = state["network_"].to("cpu")
            state["device_"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if "network_" in state:
            self.device_ = self._device()
            self.network_ = self.network_.to(self.device_)
