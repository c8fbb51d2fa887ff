"""Diagnosis algorithms as streaming stages (one algorithm per module)."""
