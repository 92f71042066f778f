"""Parallel rendering: decomposition, visibility order, compositing and drivers."""
