"""Pose-quality prediction model (paper 001, III-D, IV-C): an RBF SVM with C = 1 on [f1, f2, f3].

The paper's setting is the raw factors with f3 clipped at the RANSAC threshold and scikit-learn's
default ``gamma="scale"``.  ``standardize=True`` z-scores every factor on the training rows: unscaled, f1
(tens to hundreds) dominates the RBF distance.  The standardized variant also clips each factor into the
training rows' range before scaling: an RBF SVM's decision falls back to its intercept away from its
training data, so a pose with more inliers or a wider spread than any training pose (at 0.35 m, up to 550
inliers against a training split's 300) would be judged by the intercept alone.

Model files are JSON, never pickle: they hold the training set, the hyper-parameters and the feature
layout, and loading refits the SVM (libsvm without probability estimates is deterministic) and checks
the decision function on stored probe points, so a file is either reproduced exactly or refused.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import sklearn
from sklearn.model_selection import train_test_split
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC

from surgapp.errors import ConfigError
from surgapp.results.fileio import atomic_write_json

from .factors import FACTOR_NAMES

MODEL_FORMAT = "surgapp.glenoid.quality_predictor"
MODEL_VERSION = 1
CLIPPED_FACTOR = "f3_reproj_px"
_N_PROBES = 32


class QualityModelError(ConfigError):
    """An SVM model file cannot be used here (missing, malformed, other feature layout, not reproducible)."""


class QualityPredictor:
    """Predicts 1 (accurate) / 0 (inaccurate) for pose estimates from their quality factors."""

    def __init__(self, C: float = 1.0, standardize: bool = False, gamma: str | float = "scale", *,
                 feature_names: Sequence[str] = FACTOR_NAMES, f3_clip_px: float | None = None) -> None:
        if not C > 0:
            raise ConfigError(f"SVM C must be positive, got {C}")
        self.C = float(C)
        self.standardize = bool(standardize)
        self.gamma = gamma if isinstance(gamma, str) else float(gamma)
        self.feature_names = tuple(feature_names)
        self.f3_clip_px = None if f3_clip_px is None else float(f3_clip_px)
        self._X: np.ndarray | None = None
        self._y: np.ndarray | None = None
        self._model = None
        self._range: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def fitted(self) -> bool:
        return self._model is not None

    @property
    def variant(self) -> str:
        return "standardized" if self.standardize else "raw"

    def fit(self, X: np.ndarray, y: np.ndarray) -> "QualityPredictor":
        X = self._prepare(X)
        y = np.asarray(y).ravel()
        if len(y) != len(X):
            raise ValueError(f"{len(X)} factor rows but {len(y)} labels")
        if not np.all(np.isin(y, (0, 1))):
            raise ValueError("labels must be 0 (inaccurate) or 1 (accurate)")
        if len(np.unique(y)) < 2:
            raise ConfigError(f"the training set has only {'accurate' if y[0] else 'inaccurate'} poses "
                              f"({len(y)} of them); the SVM needs examples of both classes")
        svc = SVC(kernel="rbf", C=self.C, gamma=self.gamma)
        self._model = make_pipeline(StandardScaler(), svc) if self.standardize else svc
        self._range = (X.min(axis=0), X.max(axis=0)) if self.standardize else None
        self._model.fit(X, y.astype(int))
        self._X, self._y = X, y.astype(int)
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        return self._fitted_model().predict(self._in_range(self._prepare(X))).astype(int)

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Signed distance-like score, > 0 on the accurate side."""
        return self._fitted_model().decision_function(self._in_range(self._prepare(X)))

    def predict_with_decision(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels, decision) in one SVM evaluation; label = decision > 0, as SVC.predict for two classes."""
        d = self.decision_function(X)
        return (d > 0).astype(int), d

    def save(self, path: str | os.PathLike, *, overwrite: bool = False, provenance: dict | None = None) -> Path:
        """The model as JSON (its training rows, refitted on load); ``provenance`` (where the training data came
        from: session, seed, commit, training summary) is stored beside it and read back by :func:`provenance`."""
        model = self._fitted_model()
        probes = self._probe_points()
        doc = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "kernel": "rbf", "C": self.C,
               "gamma": self.gamma, "standardize": self.standardize, "feature_names": list(self.feature_names),
               "f3_clip_px": self.f3_clip_px, "sklearn_version": sklearn.__version__,
               "train_X": self._X.tolist(), "train_y": self._y.tolist(),
               "probe_X": probes.tolist(), "probe_decision": model.decision_function(probes).tolist(),
               "provenance": provenance or {}}
        return atomic_write_json(path, doc, overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike, *, feature_names: Sequence[str] = FACTOR_NAMES,
             f3_clip_px: float | None = None) -> "QualityPredictor":
        """Load and refit; refuse a file whose feature layout or f3 clipping differs from the caller's."""
        from surgapp.validation import json_loads
        path = Path(path)
        if not path.is_file():
            raise QualityModelError(f"SVM model file {path} does not exist; train one first")
        try:
            doc = json_loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise QualityModelError(f"{path} is not a JSON SVM model file ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT or doc.get("version") != MODEL_VERSION:
            raise QualityModelError(f"{path} is not a version-{MODEL_VERSION} pose-quality SVM file")
        stored = tuple(doc.get("feature_names", ()))
        if stored != tuple(feature_names):
            raise QualityModelError(f"SVM model {path} was trained on features {list(stored)} but this pipeline "
                                    f"produces {list(feature_names)}; retrain the predictor on these factors")
        if f3_clip_px is not None and doc.get("f3_clip_px") is not None \
                and not np.isclose(doc["f3_clip_px"], f3_clip_px):
            raise QualityModelError(f"SVM model {path} was trained with f3 clipped at {doc['f3_clip_px']} px but "
                                    f"the pipeline's RANSAC threshold is {f3_clip_px} px; retrain or use that threshold")
        try:
            pred = cls(C=doc["C"], standardize=doc["standardize"], gamma=doc["gamma"],
                       feature_names=stored, f3_clip_px=doc.get("f3_clip_px"))
            pred.fit(np.asarray(doc["train_X"], dtype=float), np.asarray(doc["train_y"], dtype=int))
            probes = np.asarray(doc["probe_X"], dtype=float)
            expected = np.asarray(doc["probe_decision"], dtype=float)
            got = pred.decision_function(probes)  # probes of the wrong width are malformed, not a crash
        except (KeyError, TypeError, ValueError) as exc:
            raise QualityModelError(f"{path} is a malformed SVM model file ({exc})") from None
        if got.shape != expected.shape or not np.allclose(got, expected, rtol=1e-6, atol=1e-6):
            raise QualityModelError(
                f"refitting {path} does not reproduce its decision function (saved with scikit-learn "
                f"{doc.get('sklearn_version')}, running {sklearn.__version__}); retrain the predictor")
        return pred

    def _prepare(self, X: np.ndarray) -> np.ndarray:
        X = np.array(X, dtype=float, ndmin=2)
        if X.ndim != 2 or X.shape[1] != len(self.feature_names):
            raise ValueError(f"factor rows must have {len(self.feature_names)} columns "
                             f"({', '.join(self.feature_names)}), got shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("factor rows contain NaN/inf: only frames with a recovered pose can be predicted")
        if self.f3_clip_px is not None and CLIPPED_FACTOR in self.feature_names:
            j = self.feature_names.index(CLIPPED_FACTOR)
            X[:, j] = np.minimum(X[:, j], self.f3_clip_px)
        return X

    def _in_range(self, X: np.ndarray) -> np.ndarray:
        """The standardized variant's factors clipped into the training rows' range (see the module docstring)."""
        return X if self._range is None else np.clip(X, *self._range)

    def _fitted_model(self):
        if self._model is None:
            raise ConfigError("the quality predictor is not trained; call fit() or load a model file")
        return self._model

    def _probe_points(self) -> np.ndarray:
        """Training rows spread over the set, plus midpoints between them (off the support vectors)."""
        idx = np.unique(np.linspace(0, len(self._X) - 1, _N_PROBES).round().astype(int))
        rows = self._X[idx]
        return np.vstack([rows, 0.5 * (rows[:-1] + rows[1:])])


def provenance(path: str | os.PathLike) -> dict:
    """The ``provenance`` a model file was saved with ({} for files saved without one)."""
    from surgapp.validation import json_loads
    try:
        doc = json_loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise QualityModelError(f"{path} is not a JSON SVM model file ({exc})") from None
    return doc.get("provenance") or {} if isinstance(doc, dict) else {}


def stratified_training_split(y: np.ndarray, fraction: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) index arrays: ``fraction`` of the rows drawn at random keeping the class ratio (IV-C)."""
    y = np.asarray(y).ravel()
    if not 0 < fraction < 1:
        raise ConfigError(f"training fraction must be in (0, 1), got {fraction}")
    counts = np.unique(y, return_counts=True)[1]
    if len(counts) < 2 or counts.min() < 2:
        raise ConfigError(f"a stratified split needs >= 2 examples of each class, got class counts "
                          f"{counts.tolist()}")
    train, test = train_test_split(np.arange(len(y)), train_size=fraction, stratify=y, random_state=seed)
    return np.sort(train), np.sort(test)
