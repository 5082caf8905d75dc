"""The application: pipeline, CLI and daemon."""
