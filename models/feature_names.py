"""The names of the feature sets (no numpy: the command line's parser reads them).

See :mod:`models.features` for what each set is.
"""

from __future__ import annotations

#: the feature sets known
FEATURE_SETS = ("laplacian", "profile")
#: the sets of a model whose parameters name none (written before the sets existed)
LEGACY_SETS = ("laplacian",)
#: the sets a new model is taught with unless told otherwise
DEFAULT_SETS = ("profile",)
