"""Experiment configs: the typed, frozen settings (schema.py: each default, meaning and check)
and the experiment files and overrides that make them (loader.py)."""
