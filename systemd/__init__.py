"""The systemd service's files, installed by ``tofcell install-service`` (docs/service.md)."""
