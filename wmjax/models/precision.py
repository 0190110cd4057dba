"""The compute dtype of V, M and C (`precision.compute_dtype`): matmuls and convolutions take
their inputs in `compute_dtype` and accumulate and return float32 (`preferred_element_type`).
Parameters, optimizer states, activations between layers, losses and the MDN's log-density stay
float32. With "float32" every helper is the plain float32 op it replaces, bit for bit; "auto"
is resolved at trace time by `wmjax.infra.hardware.concrete_compute_dtype` (a run resolves it
once, at its start, and records the result).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from wmjax.infra.hardware import concrete_compute_dtype

COMPUTE_DTYPES = ("auto", "float32", "bfloat16")


def check_compute_dtype(compute_dtype: str) -> None:
    if compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype must be one of {COMPUTE_DTYPES}, got {compute_dtype!r}")


def low_precision_dot_general(compute_dtype: str):
    """A `lax.dot_general` with inputs cast to `compute_dtype`, float32 accumulation and output
    (flax `nn.Dense(dot_general=...)`)."""
    dtype = jnp.dtype(compute_dtype)

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        return jax.lax.dot_general(
            lhs.astype(dtype),
            rhs.astype(dtype),
            dimension_numbers,
            precision=precision,
            preferred_element_type=jnp.float32,
        )

    return dot_general


def dense_kwargs(compute_dtype: str) -> dict[str, Any]:
    """Keyword arguments of `nn.Dense` for `compute_dtype` (none for float32: flax's own op)."""
    check_compute_dtype(compute_dtype)
    compute_dtype = concrete_compute_dtype(compute_dtype)
    if compute_dtype == "float32":
        return {}
    return {"dot_general": low_precision_dot_general(compute_dtype)}


def matmul(x: jax.Array, w: jax.Array, compute_dtype: str = "float32") -> jax.Array:
    """x @ w over x's last and w's first axis, float32 out."""
    compute_dtype = concrete_compute_dtype(compute_dtype)
    if compute_dtype == "float32":
        return x @ w
    dtype = jnp.dtype(compute_dtype)
    return jax.lax.dot_general(
        x.astype(dtype),
        w.astype(dtype),
        (((x.ndim - 1,), (0,)), ((), ())),
        preferred_element_type=jnp.float32,
    )


def einsum(spec: str, a: jax.Array, b: jax.Array, compute_dtype: str = "float32") -> jax.Array:
    """`jnp.einsum(spec, a, b)`, float32 out."""
    compute_dtype = concrete_compute_dtype(compute_dtype)
    if compute_dtype == "float32":
        return jnp.einsum(spec, a, b)
    dtype = jnp.dtype(compute_dtype)
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


def conv(x: jax.Array, kernel: jax.Array, compute_dtype: str = "float32", **kwargs) -> jax.Array:
    """`lax.conv_general_dilated(x, kernel, **kwargs)`, float32 out."""
    compute_dtype = concrete_compute_dtype(compute_dtype)
    if compute_dtype == "float32":
        return jax.lax.conv_general_dilated(x, kernel, **kwargs)
    dtype = jnp.dtype(compute_dtype)
    return jax.lax.conv_general_dilated(
        x.astype(dtype), kernel.astype(dtype), preferred_element_type=jnp.float32, **kwargs
    )
