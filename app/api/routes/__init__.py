"""One module per group of routes, each with its ``router``."""
