"""Viewers and report figures (matplotlib is imported only inside the functions that need it)."""
