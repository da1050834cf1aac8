"""Pure-torch model library (no Lightning, no gymnasium)."""
