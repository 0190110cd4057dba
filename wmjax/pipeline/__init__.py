"""The stages of a run (collect, V, encode, continual, figures, report) and experiment loading."""
