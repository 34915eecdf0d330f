"""Dataset layouts (``sequences``: evaluation; ``training_sets``: training only) and the low-light
simulation (``darken``).
"""
