"""Tool classifier: graph-Laplacian eigenvalue features (:mod:`models.laplacian`),
one-vs-rest RBF SVMs with the paper's decision rule (:mod:`models.classifier`), a
per-class dimension model (:mod:`models.dimensions`) and calibrated confidence
(:mod:`models.calibration`), model directories (:mod:`models.store`); ``default/`` is
the shipped model (``make model`` rebuilds it)."""
