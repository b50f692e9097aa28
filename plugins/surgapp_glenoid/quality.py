"""Pose-quality prediction model (paper 001, III-D, IV-C): an RBF SVM with C = 1 on [f1, f2, f3].

The factor scalings (``params.svm_factors``, :data:`FACTOR_SCALINGS`):

- ``raw``, the paper's setting: the factors as computed, f3 clipped at the RANSAC threshold, scikit-learn's
  default ``gamma="scale"``.
- ``standardized``: every factor z-scored on the training rows, after clipping each into the training rows'
  range.  Unscaled, f1 (tens to hundreds) dominates the RBF distance; and an RBF SVM's decision falls back to
  its intercept away from its training data, so a pose with more inliers or a wider spread than any training
  pose (at 0.35 m, up to 550 inliers against a training split's 300) would be judged by the intercept alone.
- ``relative``: standardized, with f1 taken as the share of the target model's features that are RANSAC
  inliers (f1 / |M|, |M| the target feature model's size) instead of their count.  The count scales with the
  texture a target carries: a model trained on gravel (|M| 2482, accurate poses a median 125 inliers) judged
  every pose of a coin photo (|M| 624, accurate poses a median 21 inliers) inaccurate.  The share carries from
  one target to another; on one target it is the count over a constant, so z-scored it is the same SVM.

Model files are JSON, never pickle: they hold the training set, the hyper-parameters, the factor layout and
scaling (relative f1 and the target sizes of the training rows, the range clip and the range), and loading
refits the SVM (libsvm without probability estimates is deterministic) and checks the decision function on
stored probe points, so a loaded model is applied exactly as it was trained or the file is refused.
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
MODEL_VERSION = 2
CLIPPED_FACTOR = "f3_reproj_px"
#: The factor the ``relative`` scaling divides by the target model's feature count.
RELATIVE_FACTOR = "f1_inliers"
#: ``params.svm_factors`` values, see the module docstring.
FACTOR_SCALINGS = ("raw", "standardized", "relative")
_N_PROBES = 32


class QualityModelError(ConfigError):
    """An SVM model file cannot be used here (missing, malformed, other feature layout, not reproducible)."""


class QualityPredictor:
    """Predicts 1 (accurate) / 0 (inaccurate) for pose estimates from their quality factors."""

    def __init__(self, C: float = 1.0, standardize: bool = False, gamma: str | float = "scale", *,
                 feature_names: Sequence[str] = FACTOR_NAMES, f3_clip_px: float | None = None,
                 relative_f1: bool = False, range_clip: bool | None = None) -> None:
        if not C > 0:
            raise ConfigError(f"SVM C must be positive, got {C}")
        if relative_f1 and not standardize:
            raise ConfigError("the relative f1 (inliers / target model features) is used with standardized factors")
        if relative_f1 and RELATIVE_FACTOR not in feature_names:
            raise ConfigError(f"a relative f1 needs the factor {RELATIVE_FACTOR!r} among {list(feature_names)}")
        self.C = float(C)
        self.standardize = bool(standardize)
        self.relative_f1 = bool(relative_f1)
        self.range_clip = self.standardize if range_clip is None else bool(range_clip)
        self.gamma = gamma if isinstance(gamma, str) else float(gamma)
        self.feature_names = tuple(feature_names)
        self.f3_clip_px = None if f3_clip_px is None else float(f3_clip_px)
        self._X: np.ndarray | None = None
        self._y: np.ndarray | None = None
        self._mf: np.ndarray | None = None   # the training rows' target model sizes (relative f1 only)
        self._model = None
        self._range: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def with_scaling(cls, scaling: str, **kwargs) -> "QualityPredictor":
        """A predictor for one of :data:`FACTOR_SCALINGS`."""
        if scaling not in FACTOR_SCALINGS:
            raise ConfigError(f"factor scaling {scaling!r} is not one of {', '.join(FACTOR_SCALINGS)}")
        return cls(standardize=scaling != "raw", relative_f1=scaling == "relative", **kwargs)

    @property
    def fitted(self) -> bool:
        return self._model is not None

    @property
    def variant(self) -> str:
        return "relative" if self.relative_f1 else "standardized" if self.standardize else "raw"

    def fit(self, X: np.ndarray, y: np.ndarray, model_features: np.ndarray | float | None = None) -> "QualityPredictor":
        """Train on factor rows ``X`` and labels ``y``; ``model_features`` (the target model's feature count per
        row, or one for all) is needed by the relative f1 only."""
        X = self._prepare(X)
        y = np.asarray(y).ravel()
        if len(y) != len(X):
            raise ValueError(f"{len(X)} factor rows but {len(y)} labels")
        if not np.all(np.isin(y, (0, 1))):
            raise ValueError("labels must be 0 (inaccurate) or 1 (accurate)")
        if len(np.unique(y)) < 2:
            raise ConfigError(f"the training set has only {'accurate' if y[0] else 'inaccurate'} poses "
                              f"({len(y)} of them); the SVM needs examples of both classes")
        mf = self._model_features(model_features, len(X))
        Z = self._relative(X, mf)
        svc = SVC(kernel="rbf", C=self.C, gamma=self.gamma)
        self._model = make_pipeline(StandardScaler(), svc) if self.standardize else svc
        self._range = (Z.min(axis=0), Z.max(axis=0)) if self.range_clip else None
        self._model.fit(Z, y.astype(int))
        self._X, self._y, self._mf = X, y.astype(int), mf
        return self

    def predict(self, X: np.ndarray, model_features: np.ndarray | float | None = None) -> np.ndarray:
        return (self.decision_function(X, model_features) > 0).astype(int)

    def decision_function(self, X: np.ndarray, model_features: np.ndarray | float | None = None) -> np.ndarray:
        """Signed distance-like score, > 0 on the accurate side."""
        model = self._fitted_model()
        X = self._prepare(X)
        return model.decision_function(self._in_range(self._relative(X, self._model_features(model_features, len(X)))))

    def predict_with_decision(self, X: np.ndarray, model_features: np.ndarray | float | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
        """(labels, decision) in one SVM evaluation; label = decision > 0, as SVC.predict for two classes."""
        d = self.decision_function(X, model_features)
        return (d > 0).astype(int), d

    def training_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(factor rows, labels, target model sizes or None) the predictor was trained on."""
        self._fitted_model()
        return self._X, self._y, self._mf

    def save(self, path: str | os.PathLike, *, overwrite: bool = False, provenance: dict | None = None) -> Path:
        """The model as JSON (its training rows, refitted on load); ``provenance`` (where the training data came
        from: session, seed, commit, training summary) is stored beside it and read back by :func:`provenance`."""
        self._fitted_model()
        probes, probe_mf = self._probe_points()
        doc = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "kernel": "rbf", "C": self.C,
               "gamma": self.gamma, "feature_names": list(self.feature_names), "f3_clip_px": self.f3_clip_px,
               "factors": self.variant, "standardize": self.standardize, "relative_f1": self.relative_f1,
               "relative_factor": RELATIVE_FACTOR if self.relative_f1 else None,
               "range_clip": self.range_clip,
               "train_range": None if self._range is None else [r.tolist() for r in self._range],
               "sklearn_version": sklearn.__version__,
               "train_X": self._X.tolist(), "train_y": self._y.tolist(),
               "train_model_features": None if self._mf is None else self._mf.tolist(),
               "probe_X": probes.tolist(), "probe_model_features": None if probe_mf is None else probe_mf.tolist(),
               "probe_decision": self.decision_function(probes, probe_mf).tolist(),
               "provenance": provenance or {}}
        return atomic_write_json(path, doc, overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike, *, feature_names: Sequence[str] = FACTOR_NAMES,
             f3_clip_px: float | None = None) -> "QualityPredictor":
        """Load and refit; refuse a file whose feature layout or f3 clipping differs from the caller's, or that
        does not say how its factors were scaled."""
        from surgapp.validation import json_loads
        path = Path(path)
        if not path.is_file():
            raise QualityModelError(f"SVM model file {path} does not exist; train one first")
        try:
            doc = json_loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise QualityModelError(f"{path} is not a JSON SVM model file ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT or doc.get("version") not in (1, MODEL_VERSION):
            raise QualityModelError(f"{path} is not a version-{MODEL_VERSION} pose-quality SVM file")
        if doc["version"] == 1 and doc.get("standardize"):
            raise QualityModelError(f"{path} is a version-1 model on standardized factors, which does not record "
                                    f"whether they were clipped into the training range; retrain the predictor")
        stored = tuple(doc.get("feature_names", ()))
        if stored != tuple(feature_names):
            raise QualityModelError(f"SVM model {path} was trained on features {list(stored)} but this pipeline "
                                    f"produces {list(feature_names)}; retrain the predictor on these factors")
        if f3_clip_px is not None and doc.get("f3_clip_px") is not None \
                and not np.isclose(doc["f3_clip_px"], f3_clip_px):
            raise QualityModelError(f"SVM model {path} was trained with f3 clipped at {doc['f3_clip_px']} px but "
                                    f"the pipeline's RANSAC threshold is {f3_clip_px} px; retrain or use that threshold")
        try:
            pred = cls(C=doc["C"], standardize=doc["standardize"], gamma=doc["gamma"], feature_names=stored,
                       f3_clip_px=doc.get("f3_clip_px"), relative_f1=bool(doc.get("relative_f1", False)),
                       range_clip=bool(doc.get("range_clip", False)))
            train_mf = doc.get("train_model_features")
            pred.fit(np.asarray(doc["train_X"], dtype=float), np.asarray(doc["train_y"], dtype=int),
                     None if train_mf is None else np.asarray(train_mf, dtype=float))
            probe_mf = doc.get("probe_model_features")
            probes = np.asarray(doc["probe_X"], dtype=float)
            expected = np.asarray(doc["probe_decision"], dtype=float)
            got = pred.decision_function(probes, None if probe_mf is None else np.asarray(probe_mf, dtype=float))
            stored_range = doc.get("train_range")  # probes of the wrong width are malformed, not a crash
            same_range = (stored_range is None) == (pred._range is None) and (
                stored_range is None or all(np.allclose(np.asarray(s, float), r) for s, r in zip(stored_range, pred._range)))
        except (KeyError, TypeError, ValueError, ConfigError) as exc:
            raise QualityModelError(f"{path} is a malformed SVM model file ({exc})") from None
        if not same_range:
            raise QualityModelError(f"{path}: its recorded training range does not match its training rows; "
                                    f"the file was edited, retrain the predictor")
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

    def _model_features(self, model_features: np.ndarray | float | None, n: int) -> np.ndarray | None:
        """The target model sizes per row (relative f1), checked; None for the other scalings."""
        if not self.relative_f1:
            return None
        if model_features is None:
            raise ConfigError("this quality model takes f1 relative to the target model's feature count: "
                              "give the target model's size (model_features) with the factors")
        mf = np.broadcast_to(np.asarray(model_features, dtype=float), (n,)).copy()
        if not np.all(np.isfinite(mf) & (mf > 0)):
            raise ConfigError(f"target model feature counts must be positive numbers, got {mf.min()}: the target "
                              f"photo gave no features; check the target image")
        return mf

    def _relative(self, X: np.ndarray, mf: np.ndarray | None) -> np.ndarray:
        """The SVM's input rows: f1 as the share of the target model's features that are inliers (relative f1)."""
        if mf is None:
            return X
        X = X.copy()
        X[:, self.feature_names.index(RELATIVE_FACTOR)] /= mf
        return X

    def _in_range(self, X: np.ndarray) -> np.ndarray:
        """The factors clipped into the training rows' range when the model clips (see the module docstring)."""
        return X if self._range is None else np.clip(X, *self._range)

    def _fitted_model(self):
        if self._model is None:
            raise ConfigError("the quality predictor is not trained; call fit() or load a model file")
        return self._model

    def _probe_points(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Training rows spread over the set, plus midpoints between them (off the support vectors), with
        their target model sizes (relative f1)."""
        idx = np.unique(np.linspace(0, len(self._X) - 1, _N_PROBES).round().astype(int))
        rows = self._X[idx]
        probes = np.vstack([rows, 0.5 * (rows[:-1] + rows[1:])])
        if self._mf is None:
            return probes, None
        mf = self._mf[idx]
        return probes, np.concatenate([mf, 0.5 * (mf[:-1] + mf[1:])])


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
