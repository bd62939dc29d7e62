"""Random forest / extra trees grown in parallel: each rank grows a disjoint share of the trees.

Tree i of the forest (i = 0 .. n_estimators-1) is grown by rank i % size, with its bootstrap
sample and its splitter seeded from numpy SeedSequence([seed, i]) alone, so the merged forest is
reproducible and no two trees share a seed. By default (`rows="local"`) a tree sees only its
rank's rows (no data moves; each tree is still an unbiased draw, bagging over row shares); with
`rows="all"` every rank first gathers all rows, and then the forest is bit-identical whatever
the rank count. The trees are gathered to every rank (rank 0 writes the model) and merged, in
tree-index order, into one scikit-learn forest whose prediction is the mean of its trees.
Targets are standardised (a multi-output tree sums squared errors over outputs, so units
matter); features are not (trees are invariant to monotone rescaling).
"""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor
from sklearn.tree import DecisionTreeRegressor, ExtraTreeRegressor

from learn.knn import allgather_rows
from learn.scaling import Standardizer, check_xy

_KINDS = {"random": (RandomForestRegressor, DecisionTreeRegressor),
          "extra": (ExtraTreesRegressor, ExtraTreeRegressor)}


def tree_seeds(seed: int, index: int) -> tuple[int, int]:
    """(bootstrap seed, splitter seed) of global tree `index`: a function of (seed, index) only."""
    a, b = np.random.SeedSequence([int(seed), int(index)]).generate_state(2)
    return int(a), int(b)


class ForestRegressor:
    """Data-parallel random forest (`variant="random"`) or extra trees (`variant="extra"`)."""

    kind = "forest"

    def __init__(self, n_estimators: int = 32, variant: str = "random",
                 max_depth: int | None = None, min_samples_leaf: int = 1,
                 min_samples_split: int = 2, max_features: float | str | None = 1.0,
                 bootstrap: bool | None = None, max_samples: float | None = None,
                 rows: str = "local", seed: int = 0):
        self.n_estimators = n_estimators
        self.variant = variant
        self.max_depth = max_depth
        self.min_samples_leaf = min_samples_leaf
        self.min_samples_split = min_samples_split
        self.max_features = max_features
        self.bootstrap = bootstrap
        self.max_samples = max_samples
        self.rows = rows
        self.seed = seed

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in (
            "n_estimators", "variant", "max_depth", "min_samples_leaf", "min_samples_split",
            "max_features", "bootstrap", "max_samples", "rows", "seed")}

    def _check(self) -> bool:
        if self.variant not in _KINDS:
            raise ValueError(f"forest variant must be one of {sorted(_KINDS)}, got "
                             f"{self.variant!r}")
        if self.rows not in ("local", "all"):
            raise ValueError(f"forest rows must be 'local' or 'all', got {self.rows!r}")
        if int(self.n_estimators) < 1:
            raise ValueError(f"n_estimators must be >= 1, got {self.n_estimators!r}")
        if self.max_samples is not None and not 0 < float(self.max_samples) <= 1:
            raise ValueError(f"max_samples must be in (0, 1], got {self.max_samples!r}")
        # scikit-learn's defaults: bootstrap for random forests, none for extra trees.
        return (self.variant == "random") if self.bootstrap is None else bool(self.bootstrap)

    def _tree(self, splitter_seed: int):
        cls = _KINDS[self.variant][1]
        return cls(max_depth=self.max_depth, min_samples_leaf=self.min_samples_leaf,
                   min_samples_split=self.min_samples_split, max_features=self.max_features,
                   random_state=splitter_seed)

    def fit(self, X, Y, comm=None, stats: dict | None = None) -> ForestRegressor:
        X, Y = check_xy(X, Y)
        bootstrap = self._check()
        sc = Standardizer.from_fit(X, Y, comm, stats)
        X32 = np.asarray(X, np.float32)
        T = sc.ty(Y)
        if self.rows == "all":
            X32, T = allgather_rows(comm, X32), allgather_rows(comm, T)
        rank, size = (0, 1) if comm is None else (comm.Get_rank(), comm.Get_size())
        n = X32.shape[0]
        mine = range(rank, int(self.n_estimators), size)
        if n == 0 and len(mine):
            raise ValueError(f"rank {rank} has no training rows but must grow trees "
                             f"{list(mine)[:4]}...; use rows='all' or fewer ranks")
        grown = []
        for i in mine:
            boot_seed, split_seed = tree_seeds(self.seed, i)
            tree = self._tree(split_seed)
            weight = None
            if bootstrap:
                m = n if self.max_samples is None else max(1, round(float(self.max_samples) * n))
                idx = np.random.default_rng(boot_seed).integers(0, n, m)
                weight = np.bincount(idx, minlength=n).astype(np.float64)
            elif self.max_samples is not None:
                m = max(1, round(float(self.max_samples) * n))
                idx = np.random.default_rng(boot_seed).choice(n, m, replace=False)
                weight = np.bincount(idx, minlength=n).astype(np.float64)
            tree.fit(X32, T, sample_weight=weight)
            grown.append((i, tree))
        if comm is not None and size > 1:
            grown = [t for part in comm.allgather(grown) for t in part]
        grown.sort(key=lambda it: it[0])
        assert [i for i, _ in grown] == list(range(int(self.n_estimators)))
        self.forest_ = merge_trees([t for _, t in grown], self.variant, X.shape[1], Y.shape[1])
        self.scaler_ = sc
        self.n_features_in_ = X.shape[1]
        self.n_outputs_ = Y.shape[1]
        return self

    def predict(self, X) -> np.ndarray:
        X = check_xy(X, n_features=self.n_features_in_)
        T = self.forest_.predict(np.asarray(X, np.float32))
        return self.scaler_.inv_y(T.reshape(X.shape[0], self.n_outputs_))

    def predict_trees(self, X) -> np.ndarray:
        """Per-tree raw predictions `(n_trees, rows, outputs)` (for spread / checks)."""
        X32 = np.asarray(check_xy(X, n_features=self.n_features_in_), np.float32)
        return np.stack([self.scaler_.inv_y(t.predict(X32).reshape(X32.shape[0], -1))
                         for t in self.forest_.estimators_])

    # -- store (skops document; see learn.store) --
    def to_state(self) -> dict:
        return {"forest": self.forest_, **self.scaler_.to_arrays()}

    @classmethod
    def from_state(cls, params: dict, state: dict) -> ForestRegressor:
        est = cls(**params)
        est.forest_ = state["forest"]
        est.scaler_ = Standardizer.from_arrays(state)
        est.n_features_in_ = int(est.forest_.n_features_in_)
        est.n_outputs_ = int(est.forest_.n_outputs_)
        if len(est.forest_.estimators_) != int(est.n_estimators):
            raise ValueError(f"forest file holds {len(est.forest_.estimators_)} trees, "
                             f"model.json says {est.n_estimators}")
        return est


def merge_trees(trees: list, variant: str, n_features: int, n_outputs: int):
    """One scikit-learn forest holding `trees`; its predict is the mean of theirs."""
    forest_cls, tree_cls = _KINDS[variant]
    forest = forest_cls(n_estimators=len(trees), n_jobs=1)
    forest.estimators_ = list(trees)
    forest.estimator_ = tree_cls()
    forest.n_features_in_ = int(n_features)
    forest.n_outputs_ = int(n_outputs)
    return forest
