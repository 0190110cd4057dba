"""V: the convolutional VAE of Ha & Schmidhuber (2018), in two equivalent formulations.

Encoder: 4 convs (32/64/128/256 filters, kernel 4, stride 2, ReLU, VALID; 64→31→14→6→2),
flatten (1024) → dense μ and dense log σ² (L = 32). Decoder: dense 1024 (linear, as Ha's
`dec_fc`) → 1×1×1024 → transposed convs 128 (k5), 64 (k5), 32 (k6), 3 (k6), all stride 2 VALID
(1→5→13→30→64), ReLU between, sigmoid last. 4,348,547 parameters at L = 32.

Formulations (same parameter pytree, same kernel shapes and init, so a checkpoint means the same
network either way):
- "plain": flax `nn.Conv` / `nn.ConvTranspose`, the reference.
- "fast": the same maps rearranged for CPU speed. A stride-2 conv is space-to-depth followed by a
  stride-1 conv with the kernel regrouped; a stride-2 transposed conv is one stride-1 conv that
  computes all four output phases, then depth-to-space; the transposed conv of a 1×1 input is a
  dense layer. The kernels are rearranged inside the forward pass, so gradients flow to the Ha
  layout. Both are exact reformulations (equal up to float rounding). Its stride-1 convs are
  patch matrix products (`conv_stride1_valid(gemm=True)`): everywhere by default, and only
  where V runs forward (`VAE.encode_frozen`) with `patches=False`, which leaves them to XLA's
  convolution under the gradient (docs/timings.md: which is faster depends on the CPU), but
  for the third deconvolution's kernel gradient.

V's train step holds the fast formulation's parameters in a training layout
(`VAE.training_layout`, `to_training_layout`): the first transposed conv's kernel as the
(1024, 3200) matrix its dense product reads, a permutation of Ha's HWIO kernel that checkpoints
and every other user keep.

Inputs are float images in [0, 1], NHWC. Shape legend: B batch, L latent dims, H×W×C images.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from wmjax.models import precision

Formulation = Literal["fast", "plain"]

IMAGE_SHAPE = (64, 64, 3)
ENCODER_FILTERS = (32, 64, 128, 256)
ENCODER_KERNEL = 4
DECODER_LAYERS = ((128, 5), (64, 5), (32, 6), (3, 6))  # (filters, kernel)
KERNEL_GRAD_GEMM_LAYER = (32, 6)  # the decoder layer whose kernel gradient is one product
STRIDE = 2

_kernel_init = nn.initializers.lecun_normal()  # flax's default for Conv and ConvTranspose
_bias_init = nn.initializers.zeros_init()


# ---- rearrangements used by the fast formulation --------------------------------------------


def space_to_depth(x: jax.Array) -> jax.Array:
    """(B, 2H, 2W, C) → (B, H, W, 4C), each 2×2 block's pixels as channels in (row, col, c) order."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // 2, w // 2, 4 * c)


def depth_to_space(x: jax.Array) -> jax.Array:
    """(B, H, W, 4C) with channels in (row phase, col phase, c) order → (B, 2H, 2W, C)."""
    b, h, w, c4 = x.shape
    c = c4 // 4
    x = x.reshape(b, h, w, 2, 2, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, 2 * h, 2 * w, c)


_DIMENSIONS = ("NHWC", "HWIO", "NHWC")


def _patch_matrix(x: jax.Array, kh: int, kw: int) -> jax.Array:
    """The kh×kw VALID patches of NHWC `x` as a (B·H'·W', kh·kw·C) matrix, (row, col, c) order."""
    b, out_h, out_w = x.shape[0], x.shape[1] - kh + 1, x.shape[2] - kw + 1
    taps = [x[:, r : r + out_h, s : s + out_w] for r in range(kh) for s in range(kw)]
    return jnp.concatenate(taps, axis=-1).reshape(b * out_h * out_w, kh * kw * x.shape[-1])


def _xla_conv(x: jax.Array, kernel: jax.Array, compute_dtype: str) -> jax.Array:
    return precision.conv(
        x,
        kernel,
        compute_dtype,
        window_strides=(1, 1),
        padding="VALID",
        dimension_numbers=_DIMENSIONS,
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_with_product_kernel_grad(x: jax.Array, kernel: jax.Array, compute_dtype: str):
    """XLA's stride-1 VALID convolution whose kernel gradient is one patch product."""
    return _xla_conv(x, kernel, compute_dtype)


def _conv_product_fwd(x: jax.Array, kernel: jax.Array, compute_dtype: str):
    return _xla_conv(x, kernel, compute_dtype), (x, kernel)


def _conv_product_bwd(compute_dtype: str, residuals: tuple, out_grad: jax.Array):
    x, kernel = residuals
    _, input_vjp = jax.vjp(lambda x_: _xla_conv(x_, kernel, compute_dtype), x)
    (x_grad,) = input_vjp(out_grad)
    kh, kw, _, o = kernel.shape
    patches = _patch_matrix(x, kh, kw)
    kernel_grad = precision.matmul(patches.T, out_grad.reshape(-1, o), compute_dtype)
    return x_grad, kernel_grad.reshape(kernel.shape)


_conv_with_product_kernel_grad.defvjp(_conv_product_fwd, _conv_product_bwd)


def conv_stride1_valid(
    x: jax.Array,
    kernel: jax.Array,
    compute_dtype: str = "float32",
    gemm: bool = False,
    kernel_grad_gemm: bool = False,
) -> jax.Array:
    """Stride-1 VALID cross-correlation, NHWC input and HWIO kernel.

    With `gemm`, as one matrix product of the input's k×k patches, (B·H'·W', k·k·C) in (row,
    col, c) order, with the kernel as a (k·k·C, O) matrix: the same sums in another order. Its
    gradient is then matrix products too (the kernel's: patchesᵀ × output gradient, one
    product with the batch's positions as its contraction), which XLA:CPU runs faster than a
    convolution's kernel gradient on the CPUs measured (docs/timings.md).

    With `kernel_grad_gemm` (and not `gemm`): XLA's convolution forward and for the input's
    gradient, and that one product for the kernel's gradient only.
    """
    if gemm:
        kh, kw, c, o = kernel.shape
        b, out_h, out_w = x.shape[0], x.shape[1] - kh + 1, x.shape[2] - kw + 1
        patches = _patch_matrix(x, kh, kw)
        out = precision.matmul(patches, kernel.reshape(kh * kw * c, o), compute_dtype)
        return out.reshape(b, out_h, out_w, o)
    if kernel_grad_gemm:
        return _conv_with_product_kernel_grad(x, kernel, compute_dtype)
    return _xla_conv(x, kernel, compute_dtype)


def conv_stride2_via_space_to_depth(
    x: jax.Array, kernel: jax.Array, compute_dtype: str = "float32", gemm: bool = False
) -> jax.Array:
    """VALID stride-2 conv with an even k×k HWIO kernel, as space-to-depth + stride-1 conv.

    Equals `lax.conv_general_dilated(x, kernel, (2, 2), "VALID")`: with k = 2K', tap k_i = 2a + b
    reads block a, phase b of the space-to-depth input, so the kernel regroups to K'×K'×4C×O.
    """
    k = kernel.shape[0]
    half = k // 2
    out_h = (x.shape[1] - k) // 2 + 1
    out_w = (x.shape[2] - k) // 2 + 1
    x = x[:, : 2 * (out_h + half - 1), : 2 * (out_w + half - 1)]  # drop rows no output reads
    c, o = kernel.shape[2], kernel.shape[3]
    kernel = kernel.reshape(half, 2, half, 2, c, o).transpose(0, 2, 1, 3, 4, 5)
    kernel = kernel.reshape(half, half, 4 * c, o)
    return conv_stride1_valid(space_to_depth(x), kernel, compute_dtype, gemm)


def _pad_front_to_even(kernel: jax.Array) -> jax.Array:
    """Zero-pad the spatial axes of an HWIO kernel at the front to an even size."""
    pad_h, pad_w = kernel.shape[0] % 2, kernel.shape[1] % 2
    return jnp.pad(kernel, ((pad_h, 0), (pad_w, 0), (0, 0), (0, 0)))


def conv_transpose_stride2_via_phases(
    x: jax.Array,
    kernel: jax.Array,
    compute_dtype: str = "float32",
    gemm: bool = False,
    kernel_grad_gemm: bool = False,
) -> jax.Array:
    """Flax `nn.ConvTranspose(strides=2, padding="VALID")` (kernel not flipped) as one stride-1
    conv producing the 4 output phases, then depth-to-space; output (B, 2H+k-2, 2W+k-2, O).

    Flax's op is a correlation of the 2-dilated, (k-1)-padded input with the kernel w, i.e. the
    scatter y[2i + m] += x[i]·w[k-1-m]. Padding w at the front to k̃ = 2K' and splitting
    m = 2j + r gives phase r as a full K'-tap correlation with taps w̃[2t + 1 - r].
    `gemm` and `kernel_grad_gemm` as in `conv_stride1_valid`.
    """
    kh, kw, c, o = kernel.shape
    out_h = 2 * (x.shape[1] - 1) + kh
    out_w = 2 * (x.shape[2] - 1) + kw
    kernel = _pad_front_to_even(kernel)
    half_h, half_w = kernel.shape[0] // 2, kernel.shape[1] // 2
    kernel = kernel.reshape(half_h, 2, half_w, 2, c, o)[:, ::-1, :, ::-1]  # (t, 1-r, t', 1-r')
    kernel = kernel.transpose(0, 2, 4, 1, 3, 5).reshape(half_h, half_w, c, 4 * o)
    x = jnp.pad(x, ((0, 0), (half_h - 1, half_h - 1), (half_w - 1, half_w - 1), (0, 0)))
    phases = conv_stride1_valid(x, kernel, compute_dtype, gemm, kernel_grad_gemm)
    return depth_to_space(phases)[:, :out_h, :out_w]


def conv_transpose_of_1x1_as_dense(
    x: jax.Array, kernel: jax.Array, compute_dtype: str = "float32"
) -> jax.Array:
    """Flax `nn.ConvTranspose(padding="VALID")` of a (B, 1, 1, C) input as a dense layer.

    With one input pixel the output is y[m] = x·w[k-1-m]: the flipped kernel as a C×(k·k·O) matrix.
    """
    kh, kw, c, o = kernel.shape
    return dense_matrix_product(x, dense_matrix_of(kernel), kh, compute_dtype)


def dense_matrix_of(kernel: jax.Array) -> jax.Array:
    """A transposed conv's (k, k, C, O) kernel as the (C, k·k·O) matrix of its 1×1-input
    product, flipped: `conv_transpose_of_1x1_as_dense`'s matrix (a permutation of the kernel)."""
    kh, kw, c, o = kernel.shape
    return kernel[::-1, ::-1].transpose(2, 0, 1, 3).reshape(c, kh * kw * o)


def kernel_of_dense_matrix(matrix: jax.Array, kernel_size: int) -> jax.Array:
    """The inverse of `dense_matrix_of`: (C, k·k·O) → (k, k, C, O)."""
    c, columns = matrix.shape
    o = columns // (kernel_size * kernel_size)
    kernel = matrix.reshape(c, kernel_size, kernel_size, o).transpose(1, 2, 0, 3)
    return kernel[::-1, ::-1]


def dense_matrix_product(
    x: jax.Array, matrix: jax.Array, kernel_size: int, compute_dtype: str = "float32"
) -> jax.Array:
    """(B, 1, 1, C) @ `dense_matrix_of`'s (C, k·k·O) matrix → (B, k, k, O)."""
    out = precision.matmul(x.reshape(x.shape[0], matrix.shape[0]), matrix, compute_dtype)
    return out.reshape(x.shape[0], kernel_size, kernel_size, -1)


# ---- layers -------------------------------------------------------------------------------------


class FastConv(nn.Module):
    """k×k stride-2 VALID conv with `nn.Conv`'s parameters, computed via space-to-depth."""

    features: int
    kernel_size: int = ENCODER_KERNEL
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, gemm: bool) -> jax.Array:
        """(B, H, W, C) → (B, (H-k)//2+1, (W-k)//2+1, features); `gemm` as in
        `conv_stride1_valid`."""
        shape = (self.kernel_size, self.kernel_size, x.shape[-1], self.features)
        kernel = self.param("kernel", _kernel_init, shape)
        bias = self.param("bias", _bias_init, (self.features,))
        return conv_stride2_via_space_to_depth(x, kernel, self.compute_dtype, gemm) + bias


class FastConvTranspose(nn.Module):
    """k×k stride-2 VALID transposed conv with `nn.ConvTranspose`'s parameters, via phases."""

    features: int
    kernel_size: int
    compute_dtype: str = "float32"
    gemm: bool = True
    """As in `conv_stride1_valid`."""
    kernel_grad_gemm: bool = False
    """As in `conv_stride1_valid`."""
    dense_matrix: bool = False
    """For a 1×1 input only: the kernel parameter held as `dense_matrix_of(kernel)`, the
    (C, k·k·O) matrix the product reads (V's training layout, `to_training_layout`)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """(B, H, W, C) → (B, 2H+k-2, 2W+k-2, features)."""
        k = self.kernel_size
        bias_shape = (self.features,)
        if self.dense_matrix:
            if x.shape[1] != 1 or x.shape[2] != 1:
                raise ValueError(f"dense_matrix needs a 1×1 input, got {x.shape[1:3]}")
            matrix = self.param("kernel", _kernel_init, (x.shape[-1], k * k * self.features))
            bias = self.param("bias", _bias_init, bias_shape)
            return dense_matrix_product(x, matrix, k, self.compute_dtype) + bias
        kernel = self.param("kernel", _kernel_init, (k, k, x.shape[-1], self.features))
        bias = self.param("bias", _bias_init, bias_shape)
        if x.shape[1] == x.shape[2] == 1:
            return conv_transpose_of_1x1_as_dense(x, kernel, self.compute_dtype) + bias
        phases = conv_transpose_stride2_via_phases(
            x, kernel, self.compute_dtype, self.gemm, self.kernel_grad_gemm
        )
        return phases + bias


def _conv(formulation: Formulation, features: int, compute_dtype: str) -> nn.Module:
    if formulation == "plain":
        k = ENCODER_KERNEL
        return nn.Conv(features, (k, k), (STRIDE, STRIDE), padding="VALID")
    return FastConv(features, ENCODER_KERNEL, compute_dtype)


def _conv_transpose(
    formulation: Formulation,
    features: int,
    kernel_size: int,
    compute_dtype: str,
    gemm: bool,
    dense_matrix: bool = False,
) -> nn.Module:
    if formulation == "plain":
        k = kernel_size
        return nn.ConvTranspose(features, (k, k), (STRIDE, STRIDE), padding="VALID")
    # without patches, XLA's convolutions except one product for the third deconvolution's
    # kernel gradient: 1.05× V's step on the Zen 3, the other layers' no faster (docs/timings.md)
    kernel_grad_gemm = not gemm and (features, kernel_size) == KERNEL_GRAD_GEMM_LAYER
    return FastConvTranspose(
        features, kernel_size, compute_dtype, gemm, kernel_grad_gemm, dense_matrix
    )


FIRST_DECONV = "decoder_deconvs_0"
"""The parameter scope of the decoder's first transposed conv (its 1×1 input: a dense layer)."""


def _map_first_deconv_kernel(tree: Any, fn: Callable[[Any], Any]) -> Any:
    def visit(path: tuple, leaf: Any) -> Any:
        names = [getattr(entry, "key", None) for entry in path]
        return fn(leaf) if names[-2:] == [FIRST_DECONV, "kernel"] else leaf

    return jax.tree_util.tree_map_with_path(visit, tree)


def to_training_layout(tree: Any) -> Any:
    """A pytree holding the fast formulation's parameters (the parameters themselves, or an
    optimizer state with their moments) with the first transposed conv's kernel as its dense
    matrix (`dense_matrix_of`), the layout of `VAE(training_layout=True)`. A permutation: Adam's
    steps in either layout give the same numbers, and V's step skips a 13 MB transpose."""
    return _map_first_deconv_kernel(tree, dense_matrix_of)


def from_training_layout(tree: Any) -> Any:
    """The inverse of `to_training_layout`: Ha's HWIO kernel back (what checkpoints hold)."""
    kernel_size = DECODER_LAYERS[0][1]
    return _map_first_deconv_kernel(tree, lambda m: kernel_of_dense_matrix(m, kernel_size))


def to_unit_float(images: jax.Array) -> jax.Array:
    """uint8 frames → float32 in [0, 1]; float frames pass through (as float32)."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def sample_latent(key: jax.Array, mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """Reparameterised draw z = μ + exp(½ log σ²)·ε, ε ~ N(0, I) from `key`; shapes (..., L)."""
    eps = jax.random.normal(key, mu.shape, mu.dtype)
    return mu + jnp.exp(0.5 * logvar) * eps


class VAE(nn.Module):
    """Ha & Schmidhuber's conv VAE; `formulation` picks the computation, never the parameters.

    Methods (via `model.apply(params, ..., method=...)`): `encode(x) -> (mu, logvar)`,
    `decode(z) -> images` (`decode_convs(decode_dense(z))`), and `__call__(x, key) ->
    (reconstruction, mu, logvar)`.
    """

    latent_dim: int = 32
    formulation: Formulation = "fast"
    compute_dtype: str = "float32"
    patches: bool = True
    """The fast formulation's stride-1 convs as patch matrix products in `encode` and `decode`
    (False: XLA's convolutions there); `encode_frozen` uses the products either way."""
    training_layout: bool = False
    """The fast formulation only: parameters in `to_training_layout`'s layout (V's train step);
    False: Ha's, which checkpoints and every other user hold."""

    def setup(self) -> None:
        if self.formulation not in ("fast", "plain"):
            raise ValueError(f"formulation must be 'fast' or 'plain', got {self.formulation!r}")
        dtype = self.compute_dtype
        precision.check_compute_dtype(dtype)
        if self.formulation == "plain" and dtype != "float32":
            raise ValueError("the plain formulation (the reference) computes in float32 only")
        if self.formulation == "plain" and self.training_layout:
            raise ValueError("the plain formulation (the reference) has Ha's layout only")
        self.encoder_convs = [_conv(self.formulation, f, dtype) for f in ENCODER_FILTERS]
        dense = precision.dense_kwargs(dtype)
        self.encoder_mu = nn.Dense(self.latent_dim, **dense)
        self.encoder_logvar = nn.Dense(self.latent_dim, **dense)
        self.decoder_dense = nn.Dense(4 * ENCODER_FILTERS[-1], **dense)
        self.decoder_deconvs = [
            _conv_transpose(
                self.formulation, f, k, dtype, self.patches, self.training_layout and i == 0
            )
            for i, (f, k) in enumerate(DECODER_LAYERS)
        ]

    def encode(self, x: jax.Array, gemm: bool | None = None) -> tuple[jax.Array, jax.Array]:
        """Images (B, 64, 64, 3) in [0, 1] → (μ, log σ²), each (B, L). `gemm` (the fast
        formulation only; None: `patches`): its convs as patch matrix products
        (`conv_stride1_valid`)."""
        gemm = self.patches if gemm is None else gemm
        h = x
        for conv in self.encoder_convs:
            h = nn.relu(conv(h, gemm) if self.formulation == "fast" else conv(h))
        h = h.reshape(h.shape[0], -1)
        return self.encoder_mu(h), self.encoder_logvar(h)

    def encode_frozen(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`encode` where V only runs forward (the latents of the dataset, C's and the agent's
        frames): the fast formulation's convs as patch matrix products whatever `patches` says;
        on the AMD CPU 1.5-1.6× faster than XLA's convolution at batches of 16 and 32
        (docs/timings.md)."""
        return self.encode(x, gemm=True)

    def decode(self, z: jax.Array) -> jax.Array:
        """Latents (B, L) → images (B, 64, 64, 3) in (0, 1)."""
        return self.decode_convs(self.decode_dense(z))

    def decode_dense(self, z: jax.Array) -> jax.Array:
        """The decoder's first part: latents (B, L) → the first transposed conv's output
        (B, 5, 5, 128) before its ReLU. With a 1×1 input every layer of it is a dense one."""
        h = self.decoder_dense(z).reshape(z.shape[0], 1, 1, -1)
        return self.decoder_deconvs[0](h)

    def decode_convs(self, h: jax.Array) -> jax.Array:
        """The decoder's rest: `decode_dense`'s output → images (B, 64, 64, 3) in (0, 1)."""
        h = nn.relu(h)
        last = len(self.decoder_deconvs) - 1
        for index, deconv in enumerate(self.decoder_deconvs[1:], start=1):
            h = deconv(h)
            h = nn.sigmoid(h) if index == last else nn.relu(h)
        return h

    def __call__(self, x: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Images (B, 64, 64, 3) and a PRNG key → (reconstruction (B, 64, 64, 3), μ, log σ²)."""
        mu, logvar = self.encode(x)
        return self.decode(sample_latent(key, mu, logvar)), mu, logvar


@functools.partial(jax.jit, static_argnums=0)
def init_vae_params(model: VAE, key: jax.Array) -> dict:
    """Initial parameters of `model`: LeCun-normal kernels (flax's default: a normal truncated
    at ±2, std √(1/fan_in)/0.8796) and zero biases, the same for both formulations.

    All kernels come from one draw (XLA's CPU compile time grows with every separate random
    op: flax's per-layer `init` takes several seconds to compile), so the values differ from
    `model.init`'s, not their distribution. Compiled once per distinct module. A model in the
    training layout gets the same numbers, in that layout.
    """
    if model.training_layout:
        return to_training_layout(init_vae_params(model.clone(training_layout=False), key))
    images = jax.ShapeDtypeStruct((1, *IMAGE_SHAPE), jnp.float32)
    abstract = jax.eval_shape(lambda: model.lazy_init(jax.random.PRNGKey(0), images, key))
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    kernel_sizes = [leaf.size for path, leaf in leaves if path[-1].key == "kernel"]
    draws = jax.random.truncated_normal(key, -2.0, 2.0, (sum(kernel_sizes),), jnp.float32)
    values, offset = [], 0
    for path, leaf in leaves:
        if path[-1].key != "kernel":
            values.append(jnp.zeros(leaf.shape, leaf.dtype))
            continue
        fan_in = math.prod(leaf.shape[:-1])  # receptive field × input features (HWIO, IO)
        scale = math.sqrt(1.0 / fan_in) / 0.87962566103423978
        values.append(draws[offset : offset + leaf.size].reshape(leaf.shape) * scale)
        offset += leaf.size
    return jax.tree_util.tree_unflatten(treedef, values)
