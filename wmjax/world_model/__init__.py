"""V and M: their training, batches, encoding and the rehearsal generator of M*/C*."""
