"""Evaluation: how right a result is (labels, precision and recall, aligned trajectory errors)."""
