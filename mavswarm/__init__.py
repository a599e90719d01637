"""The mavswarm command line. Nothing imports this package; it imports every room lazily."""
