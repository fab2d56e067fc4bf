"""companion.eval: single-object-tracking evaluation on annotated video (``companion eval``).

datasets.py (OTB / UAV123 layouts), metrics.py (success AUC, precision@20, mean IoU, the paper's
Overlap and Tracked), peers.py (OpenCV trackers), runner.py (one run, all trackers on the same
frames), plots.py (success / precision plots), render.py (annotated videos).
"""
