"""Pure science functions on arrays (numpy or torch): no files, no framework."""
