"""Thin Step classes, one module per step alias."""
