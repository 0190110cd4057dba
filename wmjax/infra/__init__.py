"""Infrastructure: files, guards, checkpoints, tracking, progress, RNG streams, the JAX runtime, processes."""
