"""Package data: ``scenes.json``, the ground-truth catalogue (a copy of shared/benchmark)."""
