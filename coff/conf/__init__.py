"""The Hydra config tree (one group per plugin registry); also reachable as ``conf/`` at the repository root."""
