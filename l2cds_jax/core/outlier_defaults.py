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
# The no-counterpart part scores the median pair distance of the source's NEIGHBOUR_K reference
# codes nearest to a state (odd: a value of one of them), not that of the nearest one alone: a
# regime without counterpart must span more than half of them (of 2,048 codes, about 0.3 % of
# the training states), so a lone training code far from the target does not flag the clean
# states next to it. With the nearest code alone (1) the main job's clean model flagged 2.2 % of
# its clean validation walker states by this part (4.4 % of its own training codes lie beyond
# 3 x the median); NEIGHBOUR_K is the smallest of 1, 3, 5, 7, 9, 11, 15, 21, 31 at which all
# three parts flag at most 1 % (half the 2 % bar) of those states: 0.9 %, 0.3 % by this part.
# Chosen on validation states of that model only (median3_late's run is not rescored).
NEIGHBOUR_K = 11
# The reconstruction part: beyond the largest of the source's held-out errors. Chosen on the
# main job's clean model's validation states, clean and fallen only (best F1 of 0.99, 0.995 and
# 1; the other kinds of experiments/outlier_kinds.py chose nothing).
RECONSTRUCTION_QUANTILE = 1.0
# The dynamics part: a transition's one-step residual, the RMS over coordinates of
# scale(s_next) - D(E(s) + F(E(s))), beyond the largest of the source's clean calibration
# transitions' residuals (the held-out episodes' at training time; `l2cds calibrate` stores
# those of clean transitions of another seed). Not varied: the one value measured
# (experiments/results/outliers.md).
DYNAMICS_QUANTILE = 1.0
# The fewest clean transitions `l2cds calibrate` takes: a threshold at their largest residual
# needs more than a few (one episode of the validation and test splits' 200 steps).
MIN_CALIBRATION_TRANSITIONS = 200
