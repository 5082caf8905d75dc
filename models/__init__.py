"""Tool classifier: graph-Laplacian eigenvalue features (:mod:`models.laplacian`),
one-vs-rest RBF SVMs with the paper's decision rule and a dimension check
(:mod:`models.classifier`), model directories (:mod:`models.store`); ``default/`` is
the shipped model (``make model`` rebuilds it)."""
