"""Batched simulation: many cases of one structure at once (``hil sweep``)."""
