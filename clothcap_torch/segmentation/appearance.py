"""Appearance models of the garment MRF (paper 5.2, Eq. 12): one colour GMM per class.

Colours are HSV, embedded in the HSV cone ``(s v cos 2 pi h, s v sin 2 pi h, v)`` so that hue
is circular and carries no weight where it is undefined (greys and dark colours).

The first frame has no labels: :func:`kmeans_voting` clusters the colours with k-means and lets
the body-model prior vote, per cluster, for the class it belongs to (no hand-picked seeds).
Later frames update the GMMs from the labels of previous frames (:class:`AppearancePool`): a
pool of confident samples of the last ``history`` frames plus the first frame's, so a slow
drift cannot walk a class away from what it looked like at the start; an update that makes the
first frame's samples much less likely is refused (the drift guard).
"""

from __future__ import annotations

import functools

from dataclasses import dataclass, field

import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.mixture import GaussianMixture

from ..errors import ClothCapError


class SegmentationError(ClothCapError):
    """The garment configuration does not fit what the scans show, or segmentation failed."""


def row_max(a: np.ndarray) -> np.ndarray:
    """``(N, C)`` -> ``(N, 1)`` the largest of each row: ``a.max(axis=1, keepdims=True)``, the
    same values several times faster for a few columns (numpy reduces a short axis slowly)."""
    return functools.reduce(np.maximum, (a[:, k] for k in range(a.shape[1])))[:, None]


def row_sum(a: np.ndarray) -> np.ndarray:
    """``(N, C)`` -> ``(N, 1)`` each row's sum, added column by column in order (the same
    values as ``a.sum(axis=1, keepdims=True)`` for fewer than 8 columns, where numpy adds in
    order too)."""
    return functools.reduce(np.add, (a[:, k] for k in range(a.shape[1])))[:, None]


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 or [0, 1] float sRGB -> ``(N, 3)`` float64 HSV, each in [0, 1]."""
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.size and rgb.max() > 1.0:
        rgb = rgb / 255.0
    r, g, b = (np.ascontiguousarray(rgb[:, k]) for k in range(3))
    high = np.maximum(np.maximum(r, g), b)     # not rgb.max(axis=1): reductions over the
    low = np.minimum(np.minimum(r, g), b)      # short axis are several times slower
    delta = high - low
    safe = np.where(delta > 0, delta, 1.0)
    hue = np.where(high == r, ((g - b) / safe) % 6.0,
                   np.where(high == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0)) / 6.0
    hue = np.where(delta > 0, hue, 0.0)
    sat = np.where(high > 0, delta / np.where(high > 0, high, 1.0), 0.0)
    return np.stack([hue, sat, high], axis=1)


def colour_features(rgb: np.ndarray) -> np.ndarray:
    """``(N, 3)`` sRGB -> ``(N, 3)`` float64 points of the HSV cone (see the module docstring)."""
    hsv = rgb_to_hsv(rgb)
    radius = hsv[:, 1] * hsv[:, 2]
    angle = 2.0 * np.pi * hsv[:, 0]
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), hsv[:, 2]], axis=1)


@dataclass
class ClassGMMs:
    """One Gaussian mixture per class (label order), K components each, as plain arrays:
    ``weights (C, K)``, ``means (C, K, 3)``, ``precision_chol (C, K, 3, 3)`` (Cholesky factors
    of the precisions, as scikit-learn keeps them). Fitting is scikit-learn's EM; evaluation is
    vectorised here (scikit-learn's score_samples spends most of its time in overhead)."""

    weights: np.ndarray
    means: np.ndarray
    precision_chol: np.ndarray

    @classmethod
    def fit(cls, samples: list[np.ndarray], components: int, seed: int = 0,
            init: "ClassGMMs | None" = None) -> "ClassGMMs":
        """EM per class on ``samples[c] (n_c, 3)``; ``init`` warm-starts from earlier GMMs."""
        weights, means, chol = [], [], []
        for c, x in enumerate(samples):
            if len(x) < 2 * components:
                raise SegmentationError(f"appearance model of class {c}",
                                        expected=f"at least {2 * components} colour samples",
                                        got=f"{len(x)}")
            warm = {} if init is None else {
                "weights_init": init.weights[c], "means_init": init.means[c],
                "precisions_init": init.precision_chol[c] @ np.swapaxes(
                    init.precision_chol[c], -1, -2)}
            gmm = GaussianMixture(components, covariance_type="full", reg_covar=1e-4,
                                  random_state=seed, max_iter=100, **warm).fit(x)
            weights.append(gmm.weights_)
            means.append(gmm.means_)
            chol.append(gmm.precisions_cholesky_)
        return cls(np.stack(weights), np.stack(means), np.stack(chol))

    def refit(self, samples: list[np.ndarray], components: int, seed: int = 0,
              warm: bool = False) -> tuple["ClassGMMs", list[int]]:
        """These GMMs refit by EM to ``samples[c]`` (``warm``: started from these); a class with
        fewer than ``10 * components`` samples keeps its model here (no point of it is sure of
        its colour: hair the colour of the skin); and the classes kept."""
        kept = [c for c, x in enumerate(samples) if len(x) < 10 * components]
        fit = [c for c in range(len(samples)) if c not in kept]
        out = ClassGMMs(self.weights.copy(), self.means.copy(), self.precision_chol.copy())
        if fit:
            init = ClassGMMs(self.weights[fit], self.means[fit], self.precision_chol[fit])
            new = ClassGMMs.fit([samples[c] for c in fit], components, seed,
                                init=init if warm else None)
            out.weights[fit], out.means[fit], out.precision_chol[fit] = \
                new.weights, new.means, new.precision_chol
        return out, kept

    def log_likelihood(self, features: np.ndarray) -> np.ndarray:
        """``(N, 3)`` features -> ``(N, C)`` float64 log p(x | class c) (evaluated in float32
        torch with the points on the last axis: every reduction, over the 3 dimensions and
        the K components, adds or compares whole rows, since reductions over a short axis
        are several times slower in numpy and torch alike)."""
        c, k, d, _ = self.precision_chol.shape
        chol = self.precision_chol.transpose(0, 1, 3, 2).reshape(-1, d)         # (C K 3, 3)
        offset = np.einsum("ckd,ckde->cke", self.means, self.precision_chol).reshape(-1, 1)
        log_norm = (np.log(np.diagonal(self.precision_chol, axis1=-2, axis2=-1)).sum(-1)
                    + np.log(self.weights) - 0.5 * d * np.log(2 * np.pi))     # (C, K)
        x = torch.as_tensor(np.ascontiguousarray(np.asarray(features, np.float32).T))
        # y = L^T (x - mu) with precision L L^T, for every class and component at once
        y = (torch.as_tensor(chol, dtype=torch.float32) @ x
             - torch.as_tensor(offset, dtype=torch.float32)).view(c, k, d, -1).square_()
        log_prob = functools.reduce(torch.add, (y[:, :, e] for e in range(d))).mul_(-0.5)
        log_prob += torch.as_tensor(log_norm, dtype=torch.float32)[..., None]   # (C, K, N)
        top = functools.reduce(torch.maximum, (log_prob[:, j] for j in range(k)))
        total = functools.reduce(torch.add, (torch.exp(log_prob[:, j] - top) for j in range(k)))
        return np.ascontiguousarray((total.log_() + top).double().numpy().T)

    def score(self, features: np.ndarray) -> np.ndarray:
        """``(C,)`` mean log-likelihood of ``features`` under each class."""
        return self.log_likelihood(features).mean(axis=0)

    def posterior(self, features: np.ndarray, log_prior: np.ndarray | None = None
                  ) -> np.ndarray:
        """``(N, C)`` p(class c | x): equal class weights, or ``log_prior (N, C)`` per point."""
        logp = self.log_likelihood(features)
        if log_prior is not None:
            logp = logp + log_prior
        logp -= row_max(logp)
        p = np.exp(logp)
        return p / row_sum(p)

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}weights": self.weights, f"{prefix}means": self.means,
                f"{prefix}precision_chol": self.precision_chol}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str) -> "ClassGMMs":
        return cls(*(np.asarray(arrays[f"{prefix}{k}"], np.float64)
                     for k in ("weights", "means", "precision_chol")))


def kmeans_voting(features: np.ndarray, prior_weight: np.ndarray, clusters_per_class: int,
                  seed: int = 0, max_samples: int = 40_000, overlap: float = 0.5,
                  shared: tuple[int, ...] = ()) -> np.ndarray:
    """First-frame training labels from k-means clusters and the prior's votes.

    Args:
        features: ``(N, 3)`` colour features.
        prior_weight: ``(N, C)`` how strongly the body-model prior puts each point in each class
            (1 likely, small agnostic, 0 unlikely); a point votes for its class if exactly one
            class is most likely for it.
        clusters_per_class: k-means uses ``C * clusters_per_class`` clusters.
        overlap: a cluster belongs to every class whose share in it is at least this fraction
            of the cluster's largest share.
        shared: classes likely only where another class is too (a garment's ``shared_parts``):
            without votes of their own they learn where they tie (:func:`_layered_votes`).
    Returns:
        ``(N,)`` int64 class per point, or -1 (the point trains nothing).

    A class's share in a cluster is the fraction of the class's voters that fall in it (shares,
    not counts, so that a small class such as skin is not outvoted by a large garment). A point
    keeps its vote if its colour cluster belongs to the class it voted for: a torso point whose
    colour clusters with the face is not a shirt sample. Where two classes look alike (a beige
    shirt on light skin) their clusters belong to both, and each class learns from where the
    prior makes it the likely one. A class left without a cluster takes the cluster where its
    share is largest; a ``shared`` class that is nowhere the one most likely (an inner layer)
    learns where it ties (:func:`_layered_votes`). Any other class without votes gets none: a
    garment the configuration names and the scan does not show.
    """
    n, num_classes = prior_weight.shape
    rng = np.random.default_rng(seed)
    subset = rng.choice(n, size=min(n, max_samples), replace=False)
    k = num_classes * clusters_per_class
    km = KMeans(n_clusters=k, n_init=3, random_state=seed).fit(features[subset])
    cluster = km.predict(features)
    top = prior_weight.max(axis=1, keepdims=True)
    unique = ((prior_weight == top).sum(axis=1) == 1) & (top[:, 0] > 0)
    vote = np.argmax(prior_weight, axis=1)
    votes = np.zeros((k, num_classes))
    np.add.at(votes, (cluster[unique], vote[unique]), 1.0)
    share = votes / np.maximum(votes.sum(axis=0, keepdims=True), 1.0)
    owns = (share >= overlap * share.max(axis=1, keepdims=True)) & (share > 0)
    for c in range(num_classes):
        if not owns[:, c].any() and share[:, c].max() > 0:
            owns[np.argmax(share[:, c]), c] = True
    labels = np.where(unique & owns[cluster, vote], vote, -1)
    for c in shared:     # likely only where another class is
        if votes[:, c].sum() == 0:
            labels = _layered_votes(labels, c, cluster, prior_weight, share)
    return labels.astype(np.int64)


def _layered_votes(labels: np.ndarray, c: int, cluster: np.ndarray, prior_weight: np.ndarray,
                   share: np.ndarray, contrast: float = 2.0) -> np.ndarray:
    """Training labels for class ``c`` that is never the one most likely class: a garment worn
    under another that is likely on the same parts (a shirt under an open jacket). Where ``c``
    ties for most likely, a colour cluster is ``c``'s if its share of those points is at least
    ``contrast`` times the share in it of every other class that is possible there
    (``share (K, C)``, of each class's own voters): the jacket's colour is as common on its
    sleeves, where it alone is likely, as where the two tie, and the skin's on the head and
    hands; what is common only where they tie is the shirt showing between. A class unlikely
    there does not count (trousers of the shirt's stripe colour, on the legs).

    Such a cluster is ``c``'s alone: the votes the other classes possible there cast in it are
    dropped. They are ``c`` seen where it is not expected (a shirt inside a jacket's cuffs,
    where only the jacket is likely), and kept they gave the jacket's model a component of the
    shirt's colour that took the shirt's shaded front beside the jacket (docs/decisions.md)."""
    top = prior_weight.max(axis=1)
    tied = (prior_weight[:, c] == top) & (top > 0) & (labels < 0)
    if not tied.any():
        return labels
    tied_share = np.bincount(cluster[tied], minlength=len(share)) / tied.sum()
    possible = (prior_weight[tied] > 0).mean(axis=0) > 0.5   # not unlikely where c ties
    possible[c] = False
    if not possible.any():
        return labels
    mine = tied_share > contrast * share[:, possible].max(axis=1)
    out = labels.copy()
    out[tied & mine[cluster]] = c
    elsewhere = ~tied & mine[cluster] & (labels >= 0)
    out[elsewhere & possible[np.maximum(labels, 0)]] = -1
    return out


def balanced_samples(features: np.ndarray, labels: np.ndarray, num_classes: int,
                     per_class: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Up to ``per_class`` random feature rows of every class (``labels`` -1 are skipped)."""
    out = []
    for c in range(num_classes):
        rows = np.flatnonzero(labels == c)
        if len(rows) > per_class:
            rows = rng.choice(rows, size=per_class, replace=False)
        out.append(features[rows])
    return out


@dataclass
class AppearancePool:
    """Labelled colour samples behind the GMMs: the first frame's (the anchor) and the last
    ``history`` frames'. The GMMs are refit from the pool, so the pool is the whole state."""

    anchor: list[np.ndarray]
    recent: list[list[np.ndarray]] = field(default_factory=list)
    history: int = 5

    def samples(self) -> list[np.ndarray]:
        """Per class: the anchor plus the recent frames, subsampled to equal size."""
        out = []
        for c, anchor in enumerate(self.anchor):
            recent = [frame[c] for frame in self.recent if len(frame[c])]
            if not recent:
                out.append(anchor)
                continue
            pooled = np.concatenate(recent)
            step = max(1, len(pooled) // max(len(anchor), 1))
            out.append(np.concatenate([anchor, pooled[::step]]))
        return out

    def add(self, frame_samples: list[np.ndarray]) -> None:
        self.recent.append(frame_samples)
        del self.recent[:-self.history]

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {f"anchor_{c}": a.astype(np.float64) for c, a in enumerate(self.anchor)}
        for k, frame in enumerate(self.recent):
            arrays.update({f"recent_{k}_{c}": a.astype(np.float64) for c, a in enumerate(frame)})
        arrays["history"] = np.int64(self.history)
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "AppearancePool":
        num_classes = sum(1 for key in arrays if key.startswith("anchor_"))
        anchor = [np.asarray(arrays[f"anchor_{c}"], np.float64) for c in range(num_classes)]
        recent = []
        k = 0
        while f"recent_{k}_0" in arrays:
            recent.append([np.asarray(arrays[f"recent_{k}_{c}"], np.float64)
                           for c in range(num_classes)])
            k += 1
        return cls(anchor, recent, int(arrays["history"]))


def drift(reference: ClassGMMs, new: ClassGMMs, anchor: list[np.ndarray]) -> np.ndarray:
    """Per class, how much less likely (nats per sample) the anchor samples are under ``new``
    than under ``reference`` (the GMMs of the first frame)."""
    sizes = np.array([len(a) for a in anchor])
    if not sizes.sum():
        return np.zeros(len(anchor))
    rows = np.concatenate([a for a in anchor if len(a)])
    owner = np.repeat(np.arange(len(anchor)), sizes)     # one evaluation per model, not per class
    lost = (reference.log_likelihood(rows) - new.log_likelihood(rows))[np.arange(len(rows)), owner]
    return np.bincount(owner, weights=lost, minlength=len(anchor)) / np.maximum(sizes, 1)
