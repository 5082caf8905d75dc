"""Model directories: the classifier as plain arrays plus metadata, never pickle.

A model directory holds

- ``model.npz``: the arrays (feature scaling, and per class the support vectors,
  dual coefficients, intercept and gamma, the dimension model's pose ranges and the
  Platt map of its scores), read with ``allow_pickle=False``, so loading a model
  cannot execute code;
- ``model.json``: format and software version, class names and ids, feature
  parameters with the feature version and digest, the training data digest,
  cross-validation figures, the date, and the SHA-256 of ``model.npz``.

:func:`load_model` checks all of it and refuses, with one line naming the file and
field, a model whose arrays do not match their digest (tampered or damaged), whose
format or feature version this software does not compute, whose arrays hold a NaN or
an infinity, or whose arrays do not fit together. :func:`save_model` writes each
file through :mod:`tofcell.hw.files` (an existing file replaced only by a complete
new one).
"""

from __future__ import annotations

import datetime
import hashlib
import io
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from tofcell.hw.files import write_all
from tofcell.models.classifier import (
    BOX_ID,
    FIRST_TOOL_ID,
    UNKNOWN_ID,
    BinarySvm,
    ToolClassifier,
)
from tofcell.models.dimensions import DimsModel
from tofcell.models.errors import ModelError
from tofcell.models.features import FeatureParams

FORMAT = "tofcell-model"
#: 2: the per-class dimension model (pose ranges and an open-set margin) instead of
#: taught examples with one tolerance, and Platt maps of the SVM outputs (issue 21)
FORMAT_VERSION = 2
ARRAYS = "model.npz"
META = "model.json"


@dataclass
class Model:
    """A loaded model: the classifier, how its features are computed, its metadata."""

    classifier: ToolClassifier
    features: FeatureParams
    meta: dict[str, Any]
    path: Path | None = None
    #: the bytes of ``model.npz`` as loaded (a run's log carries them: it replays on
    #: its own)
    arrays: bytes | None = None

    @property
    def class_ids(self) -> dict[str, int]:
        """Every class name the model reports, with its id (unknown and box included)."""
        ids = {"unknown": UNKNOWN_ID, "box": BOX_ID}
        ids.update({n: self.classifier.class_id(n) for n in self.classifier.class_names})
        return ids


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tofcell")
    except PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def save_model(
    out_dir: Path,
    classifier: ToolClassifier,
    features: FeatureParams,
    training: dict[str, Any],
    date: str | None = None,
) -> Path:
    """Write ``out_dir/model.npz`` and ``out_dir/model.json``; returns ``out_dir``.

    ``training`` describes the training data (at least ``digest``; e.g. the
    recordings and their classes, sample counts). ``date`` defaults to today (UTC).
    """
    if classifier.n_features != features.n_features:
        raise ModelError(
            f"classifier takes {classifier.n_features} features, parameters give "
            f"{features.n_features}"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"mean": classifier.mean, "scale": classifier.scale}
    for i, s in enumerate(classifier.svms):
        arrays[f"sv_{i}"] = s.support_vectors
        arrays[f"dual_{i}"] = s.dual_coef
        arrays[f"intercept_{i}"] = np.array([s.intercept])
        arrays[f"gamma_{i}"] = np.array([s.gamma])
        if classifier.dims_model is not None:
            arrays[f"dims_lo_{i}"] = classifier.dims_model.lo_m[i]
            arrays[f"dims_hi_{i}"] = classifier.dims_model.hi_m[i]
            if classifier.dims_model.view_m is not None:
                arrays[f"dims_view_{i}"] = classifier.dims_model.view_m[i]
    if classifier.platt is not None:
        arrays["platt"] = classifier.platt
    buf = io.BytesIO()
    np.savez(buf, allow_pickle=False, **arrays)
    blob = buf.getvalue()
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software_version": software_version(),
        "date": date or datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d"),
        "classes": [
            {"id": UNKNOWN_ID, "name": "unknown"},
            {"id": BOX_ID, "name": "box"},
            *({"id": FIRST_TOOL_ID + i, "name": n} for i, n in enumerate(classifier.class_names)),
        ],
        "features": {
            "version": features.version,
            "digest": features.digest(),
            "params": features.to_dict(),
        },
        "training": training,
        "cross_validation": classifier.info,
        "dimension_model": (
            {"margin": classifier.dims_model.margin, **classifier.dims_model.info}
            if classifier.dims_model is not None
            else None
        ),
        "calibration": "platt" if classifier.platt is not None else None,
        "arrays_sha256": hashlib.sha256(blob).hexdigest(),
    }
    # both written before either is put in place: a full disk leaves the old model
    # whole, never new arrays beside an old model.json (whose checksum they fail)
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    write_all([(out_dir / ARRAYS, blob), (out_dir / META, text.encode("utf-8"))])
    return out_dir


#: the name that stands for the model shipped in the package (``--model default``)
DEFAULT_MODEL = "default"


def model_dir_of(name: str) -> Path:
    """The folder of a model given by name: :data:`DEFAULT_MODEL` is the shipped one,
    anything else a path."""
    return default_model_dir() if name == DEFAULT_MODEL else Path(name)


def default_model_dir() -> Path:
    """The model shipped in the package (``tofcell.models``, folder ``default``), found
    through :mod:`importlib.resources`: trained on the simulator's tool shapes."""
    res = resources.files("tofcell.models") / "default"
    path = Path(str(res))
    if not (path / META).is_file():
        raise ModelError(f"{path}: the shipped default model is not installed")
    return path


def load_model(model_dir: Path | str) -> Model:
    """Load and check a model directory (see the module docstring); ModelError if
    anything is missing, tampered or incompatible."""
    d = Path(model_dir)
    meta_path, arr_path = d / META, d / ARRAYS
    for p in (meta_path, arr_path):
        if not p.is_file():
            raise ModelError(f"{p}: missing (not a model directory?)")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"{meta_path}: not readable JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelError(f"{meta_path}: field 'format' is not {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelError(
            f"{meta_path}: field 'format_version' is {meta.get('format_version')!r}, "
            f"this software reads {FORMAT_VERSION}: retrain the model"
        )
    feat = _field(meta, "features", dict, meta_path)
    params = FeatureParams.from_dict(
        _field(feat, "params", dict, meta_path), f"{meta_path}: field 'features.params'"
    )
    if feat.get("version") != params.version:
        raise ModelError(
            f"{meta_path}: field 'features.version' is {feat.get('version')!r}, this software "
            f"computes the features of {'+'.join(params.sets)} as version {params.version}: "
            "retrain the model"
        )
    if feat.get("digest") != params.digest():
        raise ModelError(f"{meta_path}: field 'features.digest' does not match 'features.params'")
    blob = arr_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != meta.get("arrays_sha256"):
        raise ModelError(
            f"{arr_path}: SHA-256 does not match field 'arrays_sha256' of {META} "
            "(tampered or damaged)"
        )
    classes = _field(meta, "classes", list, meta_path)
    try:
        ids = {int(c["id"]): str(c["name"]) for c in classes}
    except (TypeError, KeyError, ValueError):
        raise ModelError(f"{meta_path}: field 'classes': need a list of {{id, name}}") from None
    if ids.get(UNKNOWN_ID) != "unknown" or ids.get(BOX_ID) != "box":
        raise ModelError(f"{meta_path}: field 'classes': ids 0 and 1 must be unknown and box")
    names = [ids[i] for i in sorted(ids) if i >= FIRST_TOOL_ID]
    if sorted(ids) != list(range(FIRST_TOOL_ID + len(names))):
        raise ModelError(f"{meta_path}: field 'classes': ids must run 0..n without gaps")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in z.files}
    except (ValueError, OSError) as e:
        raise ModelError(f"{arr_path}: not readable ({e})") from None
    for name, a in arrays.items():  # a NaN would reach every result's confidence
        if not np.all(np.isfinite(a)):
            raise ModelError(f"{arr_path}: array {name} holds values that are not finite")
    try:
        svms = [
            BinarySvm(
                arrays[f"sv_{i}"],
                arrays[f"dual_{i}"],
                float(arrays[f"intercept_{i}"][0]),
                float(arrays[f"gamma_{i}"][0]),
            )
            for i in range(len(names))
        ]
        mean, scale = arrays["mean"], arrays["scale"]
    except KeyError as e:
        raise ModelError(f"{arr_path}: array {e} missing") from None
    n_feat = params.n_features
    if mean.shape != (n_feat,) or scale.shape != (n_feat,) or np.any(scale <= 0):
        raise ModelError(f"{arr_path}: scaling arrays do not fit {n_feat} features")
    for i, s in enumerate(svms):
        if s.support_vectors.ndim != 2 or s.support_vectors.shape[1] != n_feat:
            raise ModelError(f"{arr_path}: array sv_{i} is not (m, {n_feat})")
        if s.dual_coef.shape != (s.support_vectors.shape[0],):
            raise ModelError(f"{arr_path}: array dual_{i} does not fit sv_{i}")
    check = meta.get("dimension_model")
    dims_model = None
    if check is not None:
        try:
            margin = float(check["margin"])
            lo = [arrays[f"dims_lo_{i}"].reshape(-1, 3) for i in range(len(names))]
            hi = [arrays[f"dims_hi_{i}"].reshape(-1, 3) for i in range(len(names))]
        except (KeyError, TypeError, ValueError) as e:
            raise ModelError(f"{meta_path}: field 'dimension_model' or its arrays: {e}") from None
        if not margin >= 0 or any(a.shape != b.shape for a, b in zip(lo, hi, strict=True)):
            raise ModelError(
                f"{arr_path}: dimension model arrays dims_lo_i / dims_hi_i do not fit "
                "(or field 'dimension_model.margin' < 0)"
            )
        info = {k: v for k, v in check.items() if k != "margin"}
        # the view spread: written since 2026-12-22 (absent: one view is checked as a
        # track, the model's behaviour before)
        view = None
        have = [f"dims_view_{i}" in arrays for i in range(len(names))]
        if any(have) and not all(have):
            raise ModelError(
                f"{arr_path}: array dims_view_{have.index(False)} missing (the others are there)"
            )
        if all(have):
            view = [arrays[f"dims_view_{i}"].reshape(-1) for i in range(len(names))]
            for i, v in enumerate(view):
                if v.shape != (3,) or not np.all(v >= 0):
                    raise ModelError(f"{arr_path}: array dims_view_{i} is not 3 values >= 0")
        dims_model = DimsModel(lo, hi, margin, info, view)
    platt = None
    if meta.get("calibration") == "platt":
        platt = arrays.get("platt")
        if platt is None or platt.shape != (len(names) + 1, 2):
            raise ModelError(f"{arr_path}: array platt missing or not ({len(names) + 1}, 2)")
    elif meta.get("calibration") is not None:
        raise ModelError(f"{meta_path}: field 'calibration' is not 'platt' or null")
    try:
        clf = ToolClassifier(
            names,
            mean,
            scale,
            svms,
            dict(meta.get("cross_validation", {})),
            dims_model=dims_model,
            platt=platt,
        )
    except ModelError as e:
        raise ModelError(f"{meta_path}: field 'classes': {e}") from None
    return Model(clf, params, meta, d, blob)


def _field(d: dict[str, Any], key: str, kind: type, where: Path) -> Any:
    v = d.get(key)
    if not isinstance(v, kind):
        raise ModelError(f"{where}: field {key!r} missing or not a {kind.__name__}")
    return v
