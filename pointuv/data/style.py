"""Style labels for the coarse stage's style guidance (docs/data.md, "Prepared shape").

Each shape's K point colours (FPS order) are flattened into one K*3 vector, standardised
(sklearn `StandardScaler`), reduced by PCA to `data.style_pca` components and clustered by
k-means into `data.style_clusters` styles with a fixed seed. The model is fitted on the
training split only and saved as plain arrays (`style_model.npz`: scaler mean/scale, PCA
components/mean, k-means centres), so test shapes, and shapes prepared later, get labels from
the same model without pickles. When there are fewer training shapes than clusters (toy sets),
k is clamped to the number of distinct training shapes, and the clamp is reported.
"""

from __future__ import annotations

import warnings as warnings_module
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointuv.errors import InputDataError
from pointuv.io import atomic_save_npz


@dataclass(frozen=True)
class StyleModel:
    """Standardise -> PCA -> nearest k-means centre, as arrays.

    Attributes:
        mean, scale: (D,) float64 StandardScaler statistics (D = 3 K).
        components: (P, D) float64 PCA axes; pca_mean: (D,) float64 PCA centring (in scaled space).
        centers: (k, P) float64 k-means centres.
    """

    mean: np.ndarray
    scale: np.ndarray
    components: np.ndarray
    pca_mean: np.ndarray
    centers: np.ndarray

    @property
    def k(self) -> int:
        return int(self.centers.shape[0])

    def embed(self, point_colors: np.ndarray) -> np.ndarray:
        """(N, K, 3) or (N, 3K) colours -> (N, P) float64 PCA features."""
        x = np.asarray(point_colors, np.float64).reshape(len(point_colors), -1)
        if x.shape[1] != self.mean.shape[0]:
            raise InputDataError(
                f"style model expects {self.mean.shape[0] // 3} points per shape, got {x.shape[1] // 3}"
            )
        return ((x - self.mean) / self.scale - self.pca_mean) @ self.components.T

    def predict(self, point_colors: np.ndarray) -> np.ndarray:
        """(N, K, 3) colours -> (N,) int64 style labels (nearest centre; ties to the lower label)."""
        z = self.embed(point_colors)
        d = ((z[:, None, :] - self.centers[None]) ** 2).sum(-1)
        return d.argmin(axis=1).astype(np.int64)

    def save(self, path: str | Path) -> Path:
        return atomic_save_npz(
            path,
            scaler_mean=self.mean,
            scaler_scale=self.scale,
            pca_components=self.components,
            pca_mean=self.pca_mean,
            kmeans_centers=self.centers,
        )

    @classmethod
    def load(cls, path: str | Path) -> "StyleModel":
        z = np.load(path)
        return cls(z["scaler_mean"], z["scaler_scale"], z["pca_components"], z["pca_mean"], z["kmeans_centers"])


def fit_style_model(
    point_colors: np.ndarray, n_clusters: int, n_components: int, seed: int = 0
) -> tuple[StyleModel, list[str]]:
    """Fit the style model on training shapes.

    Args:
        point_colors: (N, K, 3) float GT colours of the training shapes' FPS points.
        n_clusters: k-means k (`data.style_clusters`, paper 40); clamped to the distinct shapes.
        n_components: PCA components (`data.style_pca`, paper 5); clamped to min(N, 3K).
        seed: k-means seed.

    Returns:
        (model, warnings): warnings say what was clamped.
    """
    # deferred: scikit-learn takes ~1 s to import and only style labelling in `prepare` fits it
    from sklearn.cluster import KMeans
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler

    point_colors = np.asarray(point_colors, np.float64)
    n = len(point_colors)
    if n == 0:
        raise InputDataError("style labels: no training shapes to fit on")
    x = point_colors.reshape(n, -1)
    warnings = []
    distinct = len(np.unique(x, axis=0))
    k = min(int(n_clusters), distinct)
    if k < n_clusters:
        why = (
            f"only {n} training shapes"
            if distinct == n
            else f"only {distinct} distinct colourings among {n} training shapes"
        )
        warnings.append(f"style_clusters={n_clusters} clamped to {k} ({why})")
    p = min(int(n_components), n, x.shape[1])
    if p < n_components:
        warnings.append(f"style_pca={n_components} clamped to {p}")
    with warnings_module.catch_warnings():
        # one or two shapes (toy sets) make sklearn's explained-variance ratios 0/0; labels are still defined
        warnings_module.simplefilter("ignore", RuntimeWarning)
        scaler = StandardScaler().fit(x)
        xs = scaler.transform(x)
        pca = PCA(n_components=p, svd_solver="full").fit(xs)
        z = pca.transform(xs)
        km = KMeans(n_clusters=k, random_state=seed, n_init=10).fit(z)
    model = StyleModel(
        mean=scaler.mean_.astype(np.float64),
        scale=scaler.scale_.astype(np.float64),
        components=pca.components_.astype(np.float64),
        pca_mean=pca.mean_.astype(np.float64),
        centers=km.cluster_centers_.astype(np.float64),
    )
    return model, warnings
