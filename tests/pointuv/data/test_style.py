"""Style labels: standardise -> PCA -> k-means, fitted on train, saved as arrays."""

import numpy as np
import pytest

from pointuv.data.style import StyleModel, fit_style_model


def _colors(n_per=6, k=32, seed=0):
    rng = np.random.default_rng(seed)
    centres = np.array([[0.9, 0.9, 0.9], [0.6, 0.4, 0.2], [0.8, 0.1, 0.6]])
    x = np.concatenate([np.clip(c + rng.normal(0, 0.03, (n_per, k, 3)), 0, 1) for c in centres])
    return x, np.repeat(np.arange(3), n_per)


def test_labels_are_deterministic_for_a_seed():
    x, _ = _colors()
    a, _ = fit_style_model(x, 3, 5, seed=7)
    b, _ = fit_style_model(x, 3, 5, seed=7)
    for f in ("mean", "scale", "components", "pca_mean", "centers"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    np.testing.assert_array_equal(a.predict(x), b.predict(x))


def test_recovers_well_separated_styles_and_matches_sklearn():
    from sklearn.cluster import KMeans
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler

    x, groups = _colors()
    model, notes = fit_style_model(x, 3, 5, seed=0)
    labels = model.predict(x)
    assert notes == []
    # same partition as the groups (labels are a permutation)
    assert len({(g, label) for g, label in zip(groups, labels)}) == 3
    flat = x.reshape(len(x), -1)
    z = PCA(5, svd_solver="full").fit_transform(StandardScaler().fit_transform(flat))
    np.testing.assert_array_equal(labels, KMeans(3, random_state=0, n_init=10).fit(z).labels_)


def test_clusters_clamp_to_training_shapes_with_a_warning():
    x, _ = _colors(n_per=1)
    model, notes = fit_style_model(x, 40, 5, seed=0)
    assert model.k == 3
    assert "style_clusters=40 clamped to 3 (only 3 training shapes)" in notes
    assert sorted(model.predict(x)) == [0, 1, 2]


def test_save_load_round_trip_labels_new_shapes(tmp_path):
    x, _ = _colors()
    model, _ = fit_style_model(x[::2], 3, 4, seed=0)
    model.save(tmp_path / "style_model.npz")
    loaded = StyleModel.load(tmp_path / "style_model.npz")
    np.testing.assert_array_equal(loaded.predict(x), model.predict(x))
    with pytest.raises(ValueError, match="expects 32 points per shape, got 16"):
        loaded.predict(x[:, :16])
    with pytest.raises(ValueError, match="no training shapes"):
        fit_style_model(np.zeros((0, 32, 3)), 3, 5)
