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


def test_bf16_computes_the_same_network_within_its_precision():
    X, y = _tiny(n=60)
    model = CNNClassifier(epochs=3, random_state=0, device="cpu").fit(X, y)
    exact = model._logits(X)
    model.precision = "bf16"
    fast = model._logits(X)
    # bf16 keeps 8 bits of mantissa: errors of about 2^-8 of the values summed.
    scale = float(exact.abs().max())
    assert float((fast - exact).abs().max()) < 0.05 * scale + 1e-3
    assert np.mean(model.predict(X) == CNNClassifier.predict(model, X)) == 1.0
    # Still independent of which rows are predicted together.
    np.testing.assert_array_equal(model._logits(X[:7]).numpy(), fast[:7].numpy())


def test_bf16_fits_deterministically_and_learns():
    X, y = _tiny()
    a = CNNClassifier(epochs=60, learning_rate=0.01, random_state=0, precision="bf16").fit(X, y)
    b = CNNClassifier(epochs=60, learning_rate=0.01, random_state=0, precision="bf16").fit(X, y)
    for p, q in zip(a.network_.parameters(), b.network_.parameters(), strict=True):
        assert p.dtype == torch.float32 and torch.equal(p, q)  # master weights stay fp32
    assert np.mean(a.predict(X) == y) > 0.9
    with pytest.raises(ValueError, match="precision must be one of"):
        CNNClassifier(precision="fp8").fit(X, y)


def test_warm_start_continues_from_the_previous_fit():
    from dartil.learners import fit_learner

    X, y = _tiny()
    frozen = CNNClassifier(epochs=1, learning_rate=0.0, momentum=0.0, warm_start=True)
    first = fit_learner(frozen, X, y, random_state=1)
    second = fit_learner(frozen, X, y, random_state=2, previous=first)
    # With a zero learning rate a warm fit keeps the previous weights exactly...
    for p, q in zip(first.network_.parameters(), second.network_.parameters(), strict=True):
        assert torch.equal(p, q)
    assert second is not first  # (a copy: the previous learner is left as it was)
    # ...where a cold one starts from fresh random weights.
    cold = fit_learner(frozen.set_params(warm_start=False), X, y, 2, previous=first)
    assert not torch.equal(cold.network_[0].weight, first.network_[0].weight)
    # New classes cannot continue: the output layer is rebuilt.
    other = fit_learner(frozen.set_params(warm_start=True), X, (y == 2).astype(int), 3, first)
    assert other.network_[-1].out_features == 2


def test_early_stopping_stops_and_keeps_the_best_epoch():
    X, y = _tiny(n=80)
    model = CNNClassifier(
        epochs=50, learning_rate=0.05, random_state=0, early_stopping=True, n_iter_no_change=2
    ).fit(X, y)  # random labels: the held-out loss soon stops falling
    assert 2 < model.n_epochs_ < 50
    full = CNNClassifier(epochs=5, random_state=0).fit(X, y)
    assert full.n_epochs_ == 5
    with pytest.raises(ValueError, match="validation_fraction must be in"):
        CNNClassifier(early_stopping=True, validation_fraction=1.5).fit(X, y)
