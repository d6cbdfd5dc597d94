import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dartil.learners import CNNClassifier  # noqa: E402


def _tiny(seed=0, n=30, size=20):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, size, size), dtype=np.uint8), rng.choice([2, 5, 7], n)


def test_architecture_is_the_papers():
    X, y = _tiny()
    model = CNNClassifier(epochs=1, random_state=0).fit(X, y)
    conv, _, _, hidden, _, out = model.network_
    assert (conv.in_channels, conv.out_channels, conv.kernel_size) == (1, 5, (7, 7))
    assert (hidden.in_features, hidden.out_features) == (5 * 14 * 14, 60)
    assert (out.in_features, out.out_features) == (60, 3)


def test_overfits_a_tiny_dataset():
    X, y = _tiny()
    model = CNNClassifier(epochs=80, learning_rate=0.01, random_state=0).fit(X, y)
    assert np.mean(model.predict(X) == y) == 1.0
    assert set(model.predict(X)) <= {2, 5, 7}
    np.testing.assert_allclose(model.predict_proba(X).sum(axis=1), 1.0, rtol=1e-5)


def test_same_seed_same_fit_on_the_cpu():
    X, y = _tiny()
    a = CNNClassifier(epochs=3, random_state=4, device="cpu").fit(X, y)
    b = CNNClassifier(epochs=3, random_state=4, device="cpu").fit(X, y)
    c = CNNClassifier(epochs=3, random_state=5, device="cpu").fit(X, y)
    for p, q in zip(a.network_.parameters(), b.network_.parameters(), strict=True):
        assert torch.equal(p, q)
    assert not all(
        torch.equal(p, q)
        for p, q in zip(a.network_.parameters(), c.network_.parameters(), strict=True)
    )


def test_channels_last_and_bad_input():
    rng = np.random.default_rng(0)
    X = rng.integers(0, 256, (10, 12, 12, 3), dtype=np.uint8)
    model = CNNClassifier(epochs=1, random_state=0).fit(X, np.arange(10) % 2)
    assert model.network_[0].in_channels == 3
    with pytest.raises(ValueError, match="X must be images"):
        CNNClassifier().fit(np.zeros((4, 5)), [0, 1, 0, 1])
    with pytest.raises(ValueError, match="smaller than kernel_size=7"):
        CNNClassifier().fit(np.zeros((4, 5, 5), dtype=np.uint8), [0, 1, 0, 1])
    with pytest.raises(ValueError, match="epochs must be a positive integer, got 0"):
        CNNClassifier(epochs=0).fit(X, np.arange(10) % 2)
    with pytest.raises(ValueError, match="device must be"):
        CNNClassifier(device="tpu").fit(X, np.arange(10) % 2)


def test_minibatches_are_converted_one_at_a_time(monkeypatch):
    """The uint8 images are never turned into one float array."""
    X, y = _tiny(n=50)
    model = CNNClassifier(epochs=1, batch_size=8, random_state=0)
    sizes = []
    original = model._batch

    def spy(images, index):
        assert images.dtype == np.uint8
        sizes.append(len(index))
        return original(images, index)

    monkeypatch.setattr(model, "_batch", spy)
    model.fit(X, y)
    assert max(sizes) == 8 and sum(sizes) == 50


def test_predictions_do_not_depend_on_the_batch():
    X, y = _tiny(n=40)
    model = CNNClassifier(epochs=2, batch_size=4, random_state=0).fit(X, y)
    whole = model._logits(X).numpy()
    one_by_one = np.concatenate([model._logits(X[i : i + 1]).numpy() for i in range(len(X))])
    np.testing.assert_array_equal(whole, one_by_one)


def test_pickles_with_its_weights():
    import pickle

    X, y = _tiny()
    model = CNNClassifier(epochs=2, random_state=0).fit(X, y)
    copy = pickle.loads(pickle.dumps(model))
    np.testing.assert_array_equal(copy.predict(X), model.predict(X))
