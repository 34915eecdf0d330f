"""OPE evaluation: metrics (``metrics``), tracker specs (``trackers``), resumable runs (``runner``),
reports and plots (``report``, ``plots``) and the ``mambatrack-eval`` command (``cli``).

Nothing is imported here, so ``from mambatrack_ros.evaluation.metrics import ope_scores`` stays light
(no torch, no OpenCV trackers) for the training and replay code that only needs the numbers.
"""
