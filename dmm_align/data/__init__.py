"""Datasets: readers of raw frames, pair construction, pair indices and DataModules."""
