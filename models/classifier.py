"""Tool classes from shape features: n one-vs-rest SVMs with a Gaussian (RBF) kernel.

The decision rule of the conveyor paper: exactly one SVM positive -> that class;
none or several -> unknown (class id 0). Then, not in the paper, the **dimension
model** (:mod:`models.dimensions`): the object's length, width and height must lie
within the family range of one of the poses the class was taught in, widened by an
open-set margin chosen on held-out teaching tracks, else it is unknown. The SVMs see
shape; the dimension model keeps a shape the model never learnt, of other size, from
being reported as the nearest taught class (a pipe as a U-channel, a bowl as a
helmet), which the SVMs alone do (``docs/classification.md``).

**Confidence** is a probability: each SVM's output is mapped by a Platt sigmoid
fitted on the outputs it gave to held-out tracks in the cross-validation
(:mod:`models.calibration`); a class's confidence is its calibrated probability.

Training (scikit-learn ``SVC``) scales the features to zero mean and unit variance
and chooses ``C`` and ``gamma`` by cross-validation over groups (the frames of one
track never sit on both sides of a fold), scored by the decision itself. A trained
model is held as plain arrays (support vectors, dual coefficients, intercepts,
scaler, dimension ranges, Platt maps): the decision function is evaluated here, and
:mod:`models.store` saves and loads the arrays without any code execution on load.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from tofcell.models.calibration import platt_apply, platt_fit, reliability
from tofcell.models.dimensions import DimsModel, fit_dims_model
from tofcell.models.errors import ModelError

T = TypeVar("T")

#: class id of "none of the trained classes"
UNKNOWN_ID = 0
#: class id of what the cuboid test calls a box (not a trained class)
BOX_ID = 1
#: first class id of the trained classes (in sorted name order)
FIRST_TOOL_ID = 2

#: bins of the reliability table (calibrated confidence of the decisions)
RELIABILITY_EDGES = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 1.0)

C_GRID = (1.0, 10.0, 100.0, 1000.0)
GAMMA_GRID = (0.01, 0.03, 0.1, 0.3, 1.0)


@dataclass(frozen=True)
class Decision:
    """What the classifier says of one feature vector (or an average of several)."""

    class_id: int  # UNKNOWN_ID, or FIRST_TOOL_ID + index of the class
    class_name: str  # "unknown" or the class name
    #: 0..1: for a class, its calibrated probability (Platt map of its SVM's output;
    #: a model without maps: sigmoid(2 f_win) * (1 - sigmoid(2 f_next))); for unknown,
    #: 1 - the highest class probability
    confidence: float


@dataclass
class BinarySvm:
    """One RBF SVM as arrays: f(x) = sum_i dual_i exp(-gamma |sv_i - x|^2) + intercept."""

    support_vectors: NDArray[np.float64]  # (m, d), in scaled feature units
    dual_coef: NDArray[np.float64]  # (m,)
    intercept: float
    gamma: float

    def decision(self, xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """f for each row of ``xs`` (n, d), already scaled."""
        k = rbf_kernel(xs, self.support_vectors, self.gamma)
        return np.asarray(k @ self.dual_coef + self.intercept, dtype=np.float64)


@dataclass
class ToolClassifier:
    """n one-vs-rest SVMs over scaled features, class names in sorted order."""

    class_names: list[str]
    mean: NDArray[np.float64]  # (d,) feature scaling
    scale: NDArray[np.float64]  # (d,)
    svms: list[BinarySvm]
    #: cross-validation figures and chosen hyper-parameters (for the metadata)
    info: dict[str, Any] = field(default_factory=dict)
    #: the per-class dimension model; None: no dimension check (the paper's rule alone)
    dims_model: DimsModel | None = None
    #: (n_classes + 1, 2) Platt maps (a, b): one per SVM output (the probability of its
    #: class), and last the decision map (of the winning SVM's output f_win onto the
    #: probability that a named class is right); None: uncalibrated
    platt: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if len(self.svms) != len(self.class_names):
            raise ModelError(f"{len(self.class_names)} class names but {len(self.svms)} SVMs")
        if sorted(self.class_names) != self.class_names or len(set(self.class_names)) != len(
            self.class_names
        ):
            raise ModelError(f"class names must be sorted and unique: {self.class_names}")

    @property
    def n_features(self) -> int:
        return int(self.mean.shape[0])

    def class_id(self, name: str) -> int:
        return FIRST_TOOL_ID + self.class_names.index(name)

    def decision_values(self, features: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, n_classes) SVM outputs for feature rows (n, d) (or one row (d,))."""
        x = np.atleast_2d(np.asarray(features, dtype=np.float64))
        if x.shape[1] != self.n_features:
            raise ValueError(f"features: need {self.n_features} per row, got {x.shape[1]}")
        xs = (x - self.mean) / self.scale
        return np.stack([s.decision(xs) for s in self.svms], axis=1)

    def decide(
        self,
        features: NDArray[np.float64],
        dims_m: NDArray[np.float64] | None = None,
        single_view: bool = False,
    ) -> list[Decision]:
        """The paper's rule for each feature row, then the dimension check for rows
        with ``dims_m`` (n, 3) or (3,): length, width, height in m, a track's fused
        ones, or with ``single_view`` one view's own (:class:`DimsModel`)."""
        return self.decide_outputs(self.decision_values(features), dims_m, single_view)

    def decide_outputs(
        self,
        f: NDArray[np.float64],
        dims_m: NDArray[np.float64] | None = None,
        single_view: bool = False,
    ) -> list[Decision]:
        """:meth:`decide` on SVM outputs already evaluated (n, n_classes)."""
        f = np.atleast_2d(np.asarray(f, dtype=np.float64))
        d = None if dims_m is None else np.atleast_2d(np.asarray(dims_m, dtype=np.float64))
        if d is not None and d.shape != (f.shape[0], 3):
            raise ValueError(f"dims_m: need ({f.shape[0]}, 3), got {d.shape}")
        return [
            self._rule(row, None if d is None else d[i], single_view) for i, row in enumerate(f)
        ]

    def dims_match(self, k: int, dims_m: NDArray[np.float64], single_view: bool = False) -> bool:
        """Whether ``dims_m`` lies within the dimension model of class index ``k`` (True
        without a dimension model: no check); ``single_view``: see :meth:`decide`."""
        if self.dims_model is None:
            return True
        return self.dims_model.accepts(k, np.asarray(dims_m, dtype=np.float64), single_view)

    def probabilities(self, f: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Calibrated class probabilities (n, k) of SVM outputs (n, k); None without
        Platt maps."""
        if self.platt is None:
            return None
        return platt_apply(self.platt[: len(self.class_names)], np.atleast_2d(f))

    def _rule(
        self, f: NDArray[np.float64], dims_m: NDArray[np.float64] | None, single_view: bool = False
    ) -> Decision:
        pos = np.flatnonzero(f > 0)
        order = np.argsort(-f)
        p = self.probabilities(f)
        if pos.size == 1 and (dims_m is None or self.dims_match(int(pos[0]), dims_m, single_view)):
            i = int(pos[0])
            if self.platt is not None:
                conf = float(platt_apply(self.platt[-1:], np.array([[f[i]]]))[0, 0])
            else:
                nxt = float(f[order[1]]) if f.size > 1 else -10.0
                conf = _sigmoid(2 * float(f[i])) * (1.0 - _sigmoid(2 * nxt))
            return Decision(FIRST_TOOL_ID + i, self.class_names[i], conf)
        if p is not None:
            return Decision(UNKNOWN_ID, "unknown", 1.0 - float(p[0].max()))
        return Decision(UNKNOWN_ID, "unknown", 1.0 - _sigmoid(2 * float(f[order[0]])))

    def predict_ids(
        self, features: NDArray[np.float64], dims_m: NDArray[np.float64] | None = None
    ) -> NDArray[np.int64]:
        return np.array([d.class_id for d in self.decide(features, dims_m)], dtype=np.int64)


def rbf_kernel(a: NDArray[np.float64], b: NDArray[np.float64], gamma: float) -> NDArray[np.float64]:
    """``exp(-gamma |a_i - b_j|^2)`` (n, m) of rows ``a`` (n, d) and ``b`` (m, d), as
    :meth:`BinarySvm.decision` evaluates it."""
    d2 = np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * a @ b.T
    return np.asarray(np.exp(-gamma * np.maximum(d2, 0.0)), dtype=np.float64)


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(min(x, 50.0), -50.0)))


#: ``average_frames`` that fuses every whole view of a track (the default)
ALL_VIEWS = 0


def last_views(views: Sequence[T], average_frames: int) -> Sequence[T]:
    """The views a track's decision fuses: its last ``average_frames`` (oldest first),
    or all of them for :data:`ALL_VIEWS`."""
    if average_frames < 0:
        raise ValueError(f"average_frames: need >= 0 (0: every view), got {average_frames}")
    return views if average_frames == ALL_VIEWS else views[-average_frames:]


def views_text(average_frames: int) -> str:
    """What :func:`last_views` fuses, in words: "every whole frame" or "the last 8
    whole frames"."""
    if average_frames == ALL_VIEWS:
        return "every whole frame"
    return f"the last {average_frames} whole frame" + ("s" if average_frames != 1 else "")


def fuse_features(
    features: NDArray[np.float64], weights: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """One feature vector of a track from its views (n, d): their mean weighted by
    ``weights`` (n,) (how well each view saw the object, e.g. its points on the object;
    None or all zero: equal weights)."""
    x = np.atleast_2d(np.asarray(features, dtype=np.float64))
    if weights is None:
        return np.asarray(x.mean(axis=0), dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (x.shape[0],) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"weights: need ({x.shape[0]},) finite and >= 0")
    if w.sum() <= 0:
        return np.asarray(x.mean(axis=0), dtype=np.float64)
    return np.asarray(w @ x / w.sum(), dtype=np.float64)


def train(
    features: NDArray[np.float64],
    labels: list[str],
    groups: NDArray[np.int64],
    dims_m: NDArray[np.float64] | None = None,
    seed: int = 0,
    folds: int = 5,
    c_grid: tuple[float, ...] = C_GRID,
    gamma_grid: tuple[float, ...] = GAMMA_GRID,
    on_step: Callable[[int, int], None] | None = None,
    weights: NDArray[np.float64] | None = None,
    group_dims_m: NDArray[np.float64] | None = None,
    group_views: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None,
) -> ToolClassifier:
    """Train the one-vs-rest SVMs on feature rows with their class names.

    ``groups`` (one id per row, e.g. the track) keep related rows in one fold.
    ``dims_m`` (n, 3), each row's length, width, height, turns on the dimension model
    (:mod:`models.dimensions`), learnt from one (length, width, height) per group:
    ``group_dims_m`` (one row per row, the same within a group: the track's fused
    dimensions), else the median of the group's rows. ``C`` and ``gamma`` (shared by
    the n SVMs) are chosen by ``folds``-fold grouped cross-validation on the decision's
    success rate per row (the dimension model included, learnt from the training
    folds); ties go to the smaller C, then the smaller gamma. Then, with the chosen
    ``C`` and ``gamma``, each held-out group's rows are fused (:func:`fuse_features`,
    weighted by ``weights``: e.g. each row's points on the object) into one track
    decision, and the SVM outputs of these held-out tracks calibrate the Platt maps
    (:mod:`models.calibration`); their reliability is in ``info``. ``group_views``
    gives, per group, the views the live decision fuses (features (n, d) and weights
    (n,): the whole views of a track the live decision fuses, :func:`last_views`,
    and their points), so that the
    maps describe the live decision; without it a group's training rows are fused.
    Deterministic for a seed. ``on_step(done, total)`` is called after each gamma's grid points
    (progress).
    """
    from sklearn.model_selection import StratifiedGroupKFold
    from sklearn.svm import SVC

    x = np.asarray(features, dtype=np.float64)
    names = sorted(set(labels))
    if len(names) < 2:
        raise ValueError(f"training needs at least two classes, got {names}")
    if x.ndim != 2 or x.shape[0] != len(labels) or x.shape[0] != len(groups):
        raise ValueError(
            f"features {x.shape}, {len(labels)} labels and {len(groups)} groups do not match"
        )
    if not np.all(np.isfinite(x)):
        raise ValueError("features: not all finite")
    y = np.array([names.index(s) for s in labels])
    groups = np.asarray(groups, dtype=np.int64)
    if dims_m is not None and np.shape(dims_m) != (x.shape[0], 3):
        raise ValueError(f"dims_m: need ({x.shape[0]}, 3), got {np.shape(dims_m)}")
    if group_dims_m is not None and np.shape(group_dims_m) != (x.shape[0], 3):
        raise ValueError(f"group_dims_m: need ({x.shape[0]}, 3), got {np.shape(group_dims_m)}")
    w_rows = None if weights is None else np.asarray(weights, dtype=np.float64)
    if w_rows is not None and w_rows.shape != (x.shape[0],):
        raise ValueError(f"weights: need ({x.shape[0]},), got {w_rows.shape}")
    dims = None if dims_m is None else np.asarray(dims_m, dtype=np.float64)
    gdims = None if group_dims_m is None else np.asarray(group_dims_m, dtype=np.float64)

    def track_dims(rows: NDArray[np.int64], k: int) -> NDArray[np.float64]:
        assert dims is not None
        sel = rows[y[rows] == k]
        out = []
        for gg in np.unique(groups[sel]):
            mine = sel[groups[sel] == gg]
            out.append(gdims[mine[0]] if gdims is not None else np.median(dims[mine], axis=0))
        return np.array(out).reshape(-1, 3)

    def dims_model(rows: NDArray[np.int64]) -> DimsModel | None:
        if dims is None:
            return None
        dev = None
        if gdims is not None:  # each view's dimensions against its track's
            dev = [dims[rows[y[rows] == k]] - gdims[rows[y[rows] == k]] for k in range(len(names))]
        return fit_dims_model([track_dims(rows, k) for k in range(len(names))], None, dev)

    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    xs = (x - mean) / scale

    def fit(
        xtr: NDArray[np.float64],
        ytr: NDArray[np.int64],
        c: float,
        g: float,
        k_tr: NDArray[np.float64] | None = None,
        k_te: NDArray[np.float64] | None = None,
    ) -> tuple[list[BinarySvm], NDArray[np.float64] | None]:
        """The n SVMs on rows ``xtr``; ``k_tr``: their kernel matrix, if computed (the
        n SVMs and every C of a fold share it: libsvm is given it precomputed); with
        ``k_te``, the kernel of test rows against ``xtr``, also their outputs (m, n)."""
        kern = rbf_kernel(xtr, xtr, g) if k_tr is None else k_tr
        out = []
        f_te = None if k_te is None else np.empty((k_te.shape[0], len(names)))
        for k in range(len(names)):
            pos = ytr == k
            if pos.all() or not pos.any():  # (a fold without this class: constant answer)
                none = np.zeros((0, xtr.shape[1]))
                out.append(BinarySvm(none, np.zeros(0), 1.0 if pos.all() else -1.0, float(g)))
                if f_te is not None:
                    f_te[:, k] = out[-1].intercept
                continue
            svc = SVC(kernel="precomputed", C=c)
            svc.fit(kern, pos.astype(int))
            svm = BinarySvm(
                np.array(xtr[svc.support_], dtype=np.float64),
                np.array(svc.dual_coef_[0], dtype=np.float64),
                float(svc.intercept_[0]),
                float(g),
            )
            out.append(svm)
            if f_te is not None and k_te is not None:
                f_te[:, k] = k_te[:, svc.support_] @ svm.dual_coef + svm.intercept
        return out, f_te

    n_groups = len(set(groups.tolist()))
    k_folds = max(2, min(folds, n_groups, int(np.bincount(y).min())))
    cv = StratifiedGroupKFold(n_splits=k_folds, shuffle=True, random_state=seed)
    splits = list(cv.split(xs, y, groups))
    fold_dims = [dims_model(tr) for tr, _ in splits]
    # the dimensions a row is checked with: its track's (the live check sees the fused
    # dimensions of a track, not one view's), else the row's own
    check = gdims if gdims is not None else dims
    scores: dict[str, float] = {}
    best: tuple[float, float, float] | None = None
    ones, zeros = np.ones(x.shape[1]), np.zeros(x.shape[1])
    # per gamma and fold one kernel matrix (train x train, test x train), shared by every
    # C and class: one fold's at a time
    hits: dict[tuple[float, float], int] = {(c, g): 0 for c in c_grid for g in gamma_grid}
    for gi, g in enumerate(gamma_grid):
        for (tr, te), dm in zip(splits, fold_dims, strict=True):
            k_tr, k_te = rbf_kernel(xs[tr], xs[tr], g), rbf_kernel(xs[te], xs[tr], g)
            for c in c_grid:
                svms, f_te = fit(xs[tr], y[tr], c, g, k_tr, k_te)
                assert f_te is not None
                clf = ToolClassifier(names, zeros, ones, svms, dims_model=dm)
                decided = clf.decide_outputs(f_te, None if check is None else check[te])
                got = np.array([dd.class_id for dd in decided])
                hits[(c, g)] += int(np.sum(got == FIRST_TOOL_ID + y[te]))
            del k_tr, k_te
        if on_step is not None:
            on_step(len(c_grid) * (gi + 1), len(c_grid) * len(gamma_grid))
    rates = {cg: h / x.shape[0] for cg, h in hits.items()}
    # in grid order: ties go to the smaller C, then the smaller gamma
    for c in c_grid:
        for g in gamma_grid:
            rate = rates[(c, g)]
            scores[f"C={c:g},gamma={g:g}"] = rate
            if best is None or rate > best[0] + 1e-12:
                best = (rate, c, g)
    assert best is not None
    rate, c, g = best
    # held-out tracks with the chosen C, gamma: fused as the live system fuses a track
    held_f: list[NDArray[np.float64]] = []
    held_y: list[int] = []
    held_ok: list[bool] = []
    held_pos: list[int] = []
    for (tr, te), dm in zip(splits, fold_dims, strict=True):
        clf = ToolClassifier(names, zeros, ones, fit(xs[tr], y[tr], c, g)[0], dims_model=dm)
        for gg in np.unique(groups[te]):
            rows = te[groups[te] == gg]
            if group_views is not None and int(gg) in group_views:
                fx = fuse_features(*group_views[int(gg)])
            else:
                fx = fuse_features(x[rows], None if w_rows is None else w_rows[rows])
            fv = clf.decision_values((fx - mean) / scale)[0]
            td = None
            if dims is not None:
                td = gdims[rows[0]] if gdims is not None else np.median(dims[rows], axis=0)
            d = clf.decide_outputs(fv, td)[0]
            held_f.append(fv)
            held_y.append(int(y[rows[0]]))
            held_ok.append(d.class_id == FIRST_TOOL_ID + int(y[rows[0]]))
            held_pos.append(d.class_id)
    hf, hy = np.array(held_f), np.array(held_y)
    per_class = [platt_fit(hf[:, k], hy == k) for k in range(len(names))]
    # the decision map: the winning output of the held-out tracks given a class, onto
    # whether that class was right (the decision also needs the others negative and
    # the dimensions to fit: a named class is right more often than its output alone says)
    named = np.array(held_pos) >= FIRST_TOOL_ID
    f_win = np.array([hf[i, p - FIRST_TOOL_ID] for i, p in enumerate(held_pos) if p >= 2])
    ok_named = np.array(held_ok, dtype=bool)[named]
    if ok_named.size and ok_named.all():
        # every held-out named track right: one label says nothing of how the
        # probability falls with the output (the fit would be a constant). The map
        # pooled over the classes instead: each class's output on every held-out track,
        # labelled whether the track is of that class (both labels always occur)
        decision_map = platt_fit(hf.ravel(), (hy[:, None] == np.arange(len(names))).ravel())
    else:  # both labels; or every one wrong, where the fitted constant (low) is honest
        decision_map = platt_fit(f_win, ok_named)
    platt = np.array([*per_class, decision_map])
    # reliability of the calibrated confidence of the held-out track decisions (in the
    # sample the decision map was fitted on, or, pooled, a superset of its outputs)
    conf = platt_apply(platt[-1:], f_win[:, None])[:, 0] if f_win.size else np.zeros(0)
    rel = reliability(conf, ok_named, RELIABILITY_EDGES)
    clf = ToolClassifier(
        names,
        mean,
        scale,
        fit(xs, y, c, g)[0],
        dims_model=dims_model(np.arange(x.shape[0])),
        platt=platt,
    )
    train_rate = float(np.mean(clf.predict_ids(x, check) == FIRST_TOOL_ID + y))
    clf.info = {
        "C": c,
        "gamma": g,
        "cv_folds": k_folds,
        "cv_success": rate,
        "cv_grid": scores,
        "cv_track_success": float(np.mean(held_ok)),
        "cv_tracks": len(held_ok),
        "cv_reliability": rel,
        "train_success": train_rate,
        "n_samples": int(x.shape[0]),
        "n_groups": n_groups,
        "seed": seed,
    }
    if clf.dims_model is not None:
        clf.info["dimension_model"] = clf.dims_model.info
    return clf
