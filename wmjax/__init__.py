"""wmjax: continual learning with world models for pseudo-rehearsal (Ketz et al., 2019), in JAX."""

__version__ = "0.1.0"
