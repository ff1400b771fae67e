"""Diagnostic plots, one module per step; explicit figure handles, Agg backend."""
