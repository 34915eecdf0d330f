"""``mambatrack-train``: stage 1 (the enhancer) and stage 2 (the tracker) on one training loop (``runtime``)."""
