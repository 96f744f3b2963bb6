"""Files: writing them safely (atomic outputs, temporaries, locked and claimed directories), where
the shipped files live, rendered frames and videos, TensorBoard curves. No domain knowledge."""
