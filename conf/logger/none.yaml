# No experiment logger (metrics.json and metrics.md are still written).
