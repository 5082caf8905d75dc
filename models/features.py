"""The classifier's feature vector of one object, and how it is computed.

Two feature sets, side by side (issue 21, ``docs/classification.md`` compares them):

- ``laplacian``: the conveyor paper's, the ``k`` smallest non-zero eigenvalues of the
  object's point-cloud graph Laplacian (:mod:`models.laplacian`);
- ``profile``: height-profile and top-outline descriptors in the object's measured
  rectangle (:mod:`models.profile`).

:class:`FeatureParams` names the sets (concatenated in the order given), their
parameters and whether the object's length, width and height follow them; it is
stored with a model and checked when the model is loaded. A model written before
the sets existed has no ``sets`` in its parameters and is the paper's set alone
(:meth:`FeatureParams.from_dict`), and such parameters are written the same way, so
its digest still holds.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from tofcell.models.errors import ModelError
from tofcell.models.feature_names import DEFAULT_SETS, FEATURE_SETS, LEGACY_SETS
from tofcell.models.laplacian import laplacian_eigenvalues
from tofcell.models.profile import N_PROFILE, SupportsRectangle, profile_features

#: per feature set, bumped when a change to its code changes its features of the same
#: input (profile 3: the height histogram spread by a kernel). A model's features
#: version is the highest of its sets' (:attr:`FeatureParams.version`): a model of the
#: paper's set alone, whose code did not change, still loads
SET_VERSIONS = {"laplacian": 2, "profile": 3}


@dataclass(frozen=True)
class FeatureParams:
    """How features are computed; stored with a model and checked when it is loaded."""

    #: eigenvalues kept after the zero one (the paper: 14)
    k: int = 14
    #: point budget after down-sampling (bounds the cost: a dense solve of this size)
    max_points: int = 150
    #: base voxel of the down-sampling (m)
    voxel_m: float = 0.012
    #: heat-kernel scale in voxels
    sigma_voxels: float = 1.0
    #: also use length, width, height (m) of the object as features (not the paper)
    with_dimensions: bool = False
    #: the feature sets, concatenated in this order (:data:`FEATURE_SETS`)
    sets: tuple[str, ...] = DEFAULT_SETS

    def __post_init__(self) -> None:
        sets = tuple(self.sets)
        object.__setattr__(self, "sets", sets)
        bad = [s for s in sets if s not in FEATURE_SETS]
        if bad or not sets or len(set(sets)) != len(sets):
            raise ValueError(f"sets: need distinct names of {list(FEATURE_SETS)}, got {list(sets)}")

    def to_dict(self) -> dict[str, object]:
        d: dict[str, object] = asdict(self)
        if self.sets == LEGACY_SETS:
            del d["sets"]  # as written before the sets existed: the digest still holds
        else:
            d["sets"] = list(self.sets)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, object], where: str) -> FeatureParams:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ModelError(f"{where}: unknown feature parameters {sorted(unknown)}")
        d = dict(d)
        sets = d.pop("sets", list(LEGACY_SETS))
        if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
            raise ModelError(f"{where}: field 'sets' must be a list of names, got {sets!r}")
        try:
            return cls(**d, sets=tuple(sets))  # type: ignore[arg-type]
        except (TypeError, ValueError) as e:
            raise ModelError(f"{where}: {e}") from None

    @property
    def version(self) -> int:
        """The features version of these sets (:data:`SET_VERSIONS`)."""
        return max(SET_VERSIONS[s] for s in self.sets)

    def digest(self) -> str:
        """Short digest of the parameters and the features version (for metadata)."""
        blob = json.dumps({"v": self.version, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def set_size(self, name: str) -> int:
        return self.k if name == "laplacian" else N_PROFILE

    @property
    def n_features(self) -> int:
        return sum(self.set_size(s) for s in self.sets) + (3 if self.with_dimensions else 0)

    def columns(self, sets: tuple[str, ...], with_dimensions: bool) -> NDArray[np.int64]:
        """Indices of the columns of ``sets`` (and the dimensions) in this vector: the
        features a subset would have computed (benchmarks compare sets on one run)."""
        start, out = 0, []
        for s in self.sets:
            n = self.set_size(s)
            if s in sets:
                out += list(range(start, start + n))
            start += n
        missing = [s for s in sets if s not in self.sets]
        if missing or (with_dimensions and not self.with_dimensions):
            raise ValueError(f"columns: {missing or 'dimensions'} not in these features")
        if list(sets) != [s for s in self.sets if s in sets]:
            raise ValueError(f"columns: {list(sets)} not in this vector's order {list(self.sets)}")
        if with_dimensions:
            out += [start, start + 1, start + 2]
        return np.asarray(out, dtype=np.int64)


def feature_vector(
    points_m: NDArray[np.float64],
    m: SupportsRectangle,
    params: FeatureParams,
    area_m2: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The classifier's features of one object from its belt-frame points (N, 3), the
    area each covers on a plane parallel to the belt (``area_m2`` (N,), for the profile;
    None: equal) and its measurement: the sets of ``params`` in order, then its
    length, width and height (m) with ``params.with_dimensions``."""
    parts = []
    for s in params.sets:
        if s == "laplacian":
            parts.append(laplacian_eigenvalues(points_m, params))
        else:
            parts.append(profile_features(points_m, m, area_m2))
    if params.with_dimensions:
        parts.append(np.array([m.length_m, m.width_m, m.height_m]))
    return np.concatenate(parts)
