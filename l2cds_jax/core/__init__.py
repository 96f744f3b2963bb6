"""L2CDS itself: the model, its losses and the match term's solver, the metrics, the jitted step
and the training loop, the run directory it writes, and what reads a trained run (outlier
scores, correspondence, export)."""
