"""One experiment end to end: the stages (stages.py), what a workdir holds and may reuse, its
files, what the stages make, their figures and text, publishing, and the variants harness."""
