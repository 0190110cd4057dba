"""`bench.flops`: V's FLOP count against a count written out layer by layer from Ha and
Schmidhuber's architecture, and the FMA peak's reading of /proc/cpuinfo."""

from __future__ import annotations

from bench.flops import (
    fma_peak_flops,
    is_zen1,
    vae_forward_flops_per_image,
    vae_train_flops_per_image,
)
from wmjax.infra.hardware import parse_cpuinfo

# (output or input positions, kernel taps, C_in, C_out) of each layer, by hand: the encoder's
# convs 64→31→14→6→2, the dense μ/log σ² and the decoder's dense, the transposed convs 1→5→13→30.
LAYERS = [
    (31 * 31, 16, 3, 32),
    (14 * 14, 16, 32, 64),
    (6 * 6, 16, 64, 128),
    (2 * 2, 16, 128, 256),
    (1, 1, 1024, 32),
    (1, 1, 1024, 32),
    (1, 1, 32, 1024),
    (1 * 1, 25, 1024, 128),
    (5 * 5, 25, 128, 64),
    (13 * 13, 36, 64, 32),
    (30 * 30, 36, 32, 3),
]


def test_vae_flops_equal_the_layer_by_layer_count():
    macs = sum(positions * taps * c_in * c_out for positions, taps, c_in, c_out in LAYERS)
    assert vae_forward_flops_per_image(32) == 2 * macs == 77_559_808
    assert vae_train_flops_per_image(32) == 3 * 2 * macs


CPUINFO = """processor	: 0
vendor_id	: {vendor}
cpu family	: {family}
model		: {model}
model name	: AMD EPYC
cpu MHz		: 2000.000
flags		: fpu avx avx2 fma
"""


def test_zen1_is_read_from_family_and_model_and_halves_the_avx2_peak():
    zen1 = CPUINFO.format(vendor="AuthenticAMD", family=23, model=1)
    zen2 = CPUINFO.format(vendor="AuthenticAMD", family=23, model=49)
    zen3 = CPUINFO.format(vendor="AuthenticAMD", family=25, model=1)
    intel = CPUINFO.format(vendor="GenuineIntel", family=6, model=143)
    assert is_zen1(zen1) and not is_zen1(zen2) and not is_zen1(zen3) and not is_zen1(intel)
    cpu = parse_cpuinfo(zen1, cores=2)
    # 2 cores x 2 FMA units x lanes x 2 FLOPs x 2 GHz: 8 AVX2 lanes, 4 on Zen 1's 128-bit units
    assert fma_peak_flops(cpu, 2.0, zen1=False) == 2 * 2 * 8 * 2 * 2.0e9
    assert fma_peak_flops(cpu, 2.0, zen1=True) == 2 * 2 * 4 * 2 * 2.0e9
