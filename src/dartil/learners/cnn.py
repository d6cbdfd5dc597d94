"""The paper's CNN policy (Sec. 6.2) as a scikit-learn style classifier, in PyTorch.

Architecture: one convolution of ``filters`` (5) kernels of ``kernel_size`` x
``kernel_size`` (7 x 7), ReLU, a fully connected layer to ``hidden_units`` (60), ReLU, a
fully connected layer to the K actions. Trained with momentum SGD on the cross-entropy:
the paper prints "learning rate 0.9", which is the momentum; its authors' code used a
learning rate of 0.003, the default here.

Images stay uint8 until a minibatch is taken: each minibatch is copied to the device
and scaled to [0, 1] there, so a dataset of many 300 x 300 frames is never held as
float. It trains on CUDA when available (``device="auto"``) and on the CPU otherwise;
on the CPU the same ``random_state`` gives the same fit at the same number of PyTorch
threads (different thread counts can change the last bits of a sum, about 1e-10).
Predictions are made in fixed-size minibatches, so an image's prediction does not depend
on the images it is predicted with. Pickling moves the weights to the CPU, so a model
fitted on a GPU loads on a worker without one.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils import check_random_state

__all__ = ["CNNClassifier"]


def _torch():
    try:
        import torch
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "CNNClassifier needs PyTorch: pip install 'dartil[torch]' (or torch>=2.2)"
        ) from None
    return torch


def _as_images(X):
    """``(n, H, W)`` or channels-last ``(n, H, W, C)`` images, never copied or loaded.

    Anything with ``shape`` and row indexing passes as it is (a memory-mapped array, or a
    :class:`dartil.data.FrameStore`): minibatches are gathered from it one at a time.
    """
    if not (hasattr(X, "shape") and hasattr(X, "__getitem__")):
        X = np.asarray(X)
    if len(X.shape) not in (3, 4):
        raise ValueError(f"X must be images of shape (n, H, W) or (n, H, W, C), got {X.shape}")
    return X


def _image_shape(images) -> tuple[int, int, int]:
    """(height, width, channels)."""
    shape = images.shape
    return (shape[1], shape[2], shape[3] if len(shape) == 4 else 1)


class CNNClassifier(ClassifierMixin, BaseEstimator):
    """A small convolutional image classifier with the paper's architecture.

    Args:
        filters: convolution kernels (5 in the paper).
        kernel_size: their side (7).
        hidden_units: width of the hidden fully connected layer (60).
        learning_rate: SGD step size (0.003).
        momentum: SGD momentum (0.9).
        epochs: passes over the data per fit.
        batch_size: images per minibatch.
        device: ``"auto"`` (CUDA if available), ``"cpu"`` or ``"cuda"``.
        random_state: seed of the initial weights and of the minibatch order.
        verbose: print the mean loss of every epoch.
    """

    def __init__(
        self,
        filters: int = 5,
        kernel_size: int = 7,
        hidden_units: int = 60,
        learning_rate: float = 0.003,
        momentum: float = 0.9,
        epochs: int = 10,
        batch_size: int = 64,
        device: str = "auto",
        random_state: int | None = None,
        verbose: bool = False,
    ) -> None:
        self.filters = filters
        self.kernel_size = kernel_size
        self.hidden_units = hidden_units
        self.learning_rate = learning_rate
        self.momentum = momentum
        self.epochs = epochs
        self.batch_size = batch_size
        self.device = device
        self.random_state = random_state
        self.verbose = verbose

    def _device(self):
        torch = _torch()
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {self.device!r}")
        return torch.device(self.device)

    def _network(self, height: int, width: int, channels: int, n_classes: int):
        nn = _torch().nn
        if height < self.kernel_size or width < self.kernel_size:
            raise ValueError(
                f"images of {height} x {width} are smaller than kernel_size={self.kernel_size}"
            )
        features = self.filters * (height - self.kernel_size + 1) * (width - self.kernel_size + 1)
        return nn.Sequential(
            nn.Conv2d(channels, self.filters, self.kernel_size),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(features, self.hidden_units),
            nn.ReLU(),
            nn.Linear(self.hidden_units, n_classes),
        )

    def _batch(self, images: np.ndarray, index):
        """One minibatch on the device, NCHW float in [0, 1]: converted here, not before."""
        torch = _torch()
        rows = np.ascontiguousarray(images[index])
        if rows.ndim == 3:
            rows = rows[..., None]
        chunk = torch.from_numpy(rows).to(self.device_, non_blocking=True).permute(0, 3, 1, 2)
        return chunk.float().div_(255.0) if images.dtype == np.uint8 else chunk.float()

    def fit(self, X, y) -> CNNClassifier:
        torch = _torch()
        for name in ("epochs", "batch_size", "filters", "kernel_size", "hidden_units"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        images = _as_images(X)
        self.classes_, targets = np.unique(np.asarray(y), return_inverse=True)
        if len(images) != len(targets):
            raise ValueError(f"X has {len(images)} images but y has {len(targets)} labels")
        rng = check_random_state(self.random_state)
        seed = int(rng.integers(2**31)) if hasattr(rng, "integers") else int(rng.randint(2**31))
        self.device_ = self._device()
        devices = [self.device_.index or 0] if self.device_.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            network = self._network(*_image_shape(images), len(self.classes_)).to(self.device_)
        optimizer = torch.optim.SGD(
            network.parameters(), lr=self.learning_rate, momentum=self.momentum
        )
        loss_function = torch.nn.CrossEntropyLoss()
        order = np.random.default_rng(seed)
        labels = torch.from_numpy(targets.astype(np.int64)).to(self.device_)
        network.train()
        for epoch in range(self.epochs):
            total = 0.0
            permutation = order.permutation(len(images))
            for start in range(0, len(images), self.batch_size):
                index = permutation[start : start + self.batch_size]
                optimizer.zero_grad()
                loss = loss_function(network(self._batch(images, index)), labels[index])
                loss.backward()
                optimizer.step()
                total += float(loss.detach()) * len(index)
            if self.verbose:
                print(f"epoch {epoch + 1}/{self.epochs}: loss {total / len(images):.4f}")
        network.eval()
        self.network_ = network
        return self

    def _logits(self, X):
        """Logits in fixed-size minibatches, the last one padded.

        Floating-point results can depend on the batch size, so a fixed size keeps an
        image's prediction independent of which other images it is predicted with (of how
        episodes are split across workers, or of how many are still running).
        """
        torch = _torch()
        images = _as_images(X)
        size, outputs = 4 * self.batch_size, []
        with torch.no_grad():
            for start in range(0, len(images), size):
                index = np.arange(start, min(start + size, len(images)))
                padded = np.concatenate([index, np.full(size - len(index), index[-1])])
                outputs.append(self.network_(self._batch(images, padded))[: len(index)])
        return torch.cat(outputs) if outputs else torch.empty((0, len(self.classes_)))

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

    def predict_proba(self, X) -> np.ndarray:
        return _torch().softmax(self._logits(X), dim=1).cpu().numpy()

    def predict(self, X) -> np.ndarray:
        return self.classes_[self._logits(X).argmax(dim=1).cpu().numpy()]
