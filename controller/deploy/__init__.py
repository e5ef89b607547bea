"""Deployment files installed by ``cablebot service install``: the systemd unit template and an
example robot description for real drives (see controller/commands/service.py)."""
