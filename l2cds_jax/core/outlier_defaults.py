"""The outlier rule's defaults (outliers.py scores with them): which calibration scores 1, and
its quantiles and factor. Apart from outliers.py so that `l2cds correspond --help` shows them
without loading JAX."""

QUANTILE = 0.99
CALIBRATIONS = ("combined", "reconstruction", "target", "pair", "neighbour")
DEFAULT_CALIBRATION = "combined"
# The parts of "combined": novelty beyond the largest of the source's own calibration distances
# (quantile 1), no counterpart beyond 3 x the median. Chosen on validation states of two runs
# (experiments/results/outliers.md): the main job's clean model with fallen walker states, and
# make outliers' median3_late run, trained on walker data 10 % fallen.
NOVELTY_QUANTILE = 1.0
NEIGHBOUR_FACTOR = 3.0
# The reconstruction part: beyond the largest of the source's held-out errors. Chosen on the
# main job's clean model's validation states, clean and fallen only (best F1 of 0.99, 0.995 and
# 1; the other kinds of experiments/outlier_kinds.py chose nothing).
RECONSTRUCTION_QUANTILE = 1.0
