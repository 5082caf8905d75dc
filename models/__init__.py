"""Tool classifier and its stored models (graph-Laplacian eigenvalues + one-vs-rest SVMs).

Empty until the classifier issue; stored model directories will live beside this file.
"""
