"""Flax modules of the world model (V, M) and the controller (C); no losses here."""
