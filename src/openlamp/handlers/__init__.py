"""Data handlers: one per input kind, all with one interface (a message in, FactorData out)."""
