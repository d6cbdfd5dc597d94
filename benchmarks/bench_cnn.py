"""Training throughput of the paper's CNN at 300 x 300: dartil's paths beside plain PyTorch.

    python benchmarks/bench_cnn.py [--frames 512] [--threads 2] [--bf16]

Prints frames/s of one training epoch (batch 64, momentum SGD) for: the plain PyTorch
network (nn.Conv2d 1 -> 5, 7 x 7, ReLU, nn.Linear 432,180 -> 60, ReLU, 60 -> 5, with a
hand-written loop) under glibc's default malloc; then, after
:func:`dartil.freed_memory.keep_freed_memory` (as dartil's learners call it), the same
network, in channels-last memory format and in bf16 autocast; dartil's CNNClassifier in
fp32 and in bf16 (``precision="bf16"``: bf16 products with fp32 accumulation, AMX tiles
where the CPU has them); dartil's ``convolution="space-to-depth"`` (the same network on
3 x 3 blocks, :mod:`dartil.learners.space_to_depth`) in fp32 and bf16; and where one
step's time goes (the convolution forward and weight gradient, the fully connected
layer as nn.Linear and as dartil's fused ReLU + FC layer, the SGD update, plain and
fused). Each row is printed as it is measured, after the machine's line. The bf16 rows
run only where the CPU has bf16 instructions (``avx512_bf16`` or ``amx_bf16``), or with
``--bf16``: elsewhere bf16 is emulated, many times slower than fp32.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator

import numpy as np
import torch
from torch import nn

from dartil.freed_memory import keep_freed_memory
from dartil.learners import CNNClassifier
from dartil.learners.space_to_depth import SpaceToDepthCNN, _HiddenLayer
from dartil.machine import has_bf16, summary

SIDE, FEATURES = 300, 5 * 294 * 294


def _best(function, repeats: int = 3) -> float:
    function()  # warm-up: allocations, oneDNN kernels chosen
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def _network():
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv2d(1, 5, 7),
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(FEATURES, 60),
        nn.ReLU(),
        nn.Linear(60, 5),
    )


def plain(
    images: torch.Tensor, labels: torch.Tensor, channels_last: bool = False, bf16: bool = False
) -> float:
    network = _network()
    if channels_last:
        network = network.to(memory_format=torch.channels_last)
        images = images.contiguous(memory_format=torch.channels_last)
    optimizer = torch.optim.SGD(network.parameters(), lr=0.003, momentum=0.9)
    loss = nn.CrossEntropyLoss()

    def epoch():
        for start in range(0, len(images), 64):
            optimizer.zero_grad()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                value = loss(network(images[start : start + 64]), labels[start : start + 64])
            value.backward()
            optimizer.step()

    return len(images) / _best(epoch)


def dartil_cnn(
    frames: np.ndarray, labels: np.ndarray, precision: str, convolution: str = "direct"
) -> float:
    model = CNNClassifier(
        epochs=1, random_state=0, device="cpu", precision=precision, convolution=convolution
    )
    return len(frames) / _best(lambda: model.fit(frames, labels))


def breakdown(bf16: bool = True) -> Iterator[tuple[str, float]]:
    """(part, frames/s) of each part of one step on a batch of 64, as each is measured."""
    x = torch.rand(64, 1, SIDE, SIDE)
    conv = nn.Conv2d(1, 5, 7)
    with torch.no_grad():  # (measured inside, yielded outside: grad mode is per thread)
        rate = 64 / _best(lambda: conv(x))
    yield "conv forward", rate
    yield "conv forward + weight gradient", 64 / _best(lambda: conv(x).sum().backward())
    blocks = SpaceToDepthCNN(_network(), SIDE, SIDE, 3)
    functional = torch.nn.functional

    def block_conv():
        pieces = functional.pixel_unshuffle(x, 3).contiguous(memory_format=torch.channels_last)
        return functional.conv2d(pieces, blocks.block_kernel(), blocks.bias.repeat_interleave(9))

    with torch.no_grad():
        rate = 64 / _best(block_conv)
    yield "space-to-depth conv forward", rate
    yield (
        "space-to-depth conv forward + weight gradient",
        64 / _best(lambda: block_conv().sum().backward()),
    )
    hidden = torch.rand(64, FEATURES, requires_grad=True)
    linear = nn.Linear(FEATURES, 60)
    yield "FC 432,180 -> 60 forward + backward", 64 / _best(lambda: linear(hidden).sum().backward())
    weight = torch.rand(FEATURES, 60, requires_grad=True)  # input-major, as dartil keeps it
    bias = torch.rand(60, requires_grad=True)
    for dtype, name in ((torch.float32, "fp32"), (torch.bfloat16, "bf16"))[: 1 + bf16]:
        maps = torch.rand(64, FEATURES).to(dtype).requires_grad_()
        rate = 64 / _best(
            lambda maps=maps: _HiddenLayer.apply(maps.clone(), weight, bias).sum().backward()
        )
        yield f"dartil's ReLU + FC layer, forward + backward, {name}", rate
    network = _network()
    for parameter in network.parameters():
        parameter.grad = torch.zeros_like(parameter)
    optimizer = torch.optim.SGD(network.parameters(), lr=0.003, momentum=0.9)
    yield "SGD update (momentum)", 64 / _best(optimizer.step)
    fused = torch.optim.SGD(network.parameters(), lr=0.003, momentum=0.9, fused=True)
    yield "SGD update (momentum), fused (as dartil's)", 64 / _best(fused.step)


def _row(name: str, rate: float, base: float) -> None:
    print(f"{name:48s} {rate:7.0f} frames/s  ({rate / base:.2f}x)", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=512)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--bf16", action="store_true", help="run the bf16 rows on a CPU without bf16 as well"
    )
    args = parser.parse_args()
    print(f"machine: {summary()}")  # where these numbers were measured
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (args.frames, SIDE, SIDE), dtype=np.uint8)
    labels = rng.integers(0, 5, args.frames)
    images = torch.from_numpy(frames[:, None]).float() / 255
    targets = torch.from_numpy(labels)
    print(f"{args.frames} frames of {SIDE} x {SIDE}, batch 64, {args.threads} threads")
    device = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU"
    print(f"PyTorch {torch.__version__}, {device} (every path here runs on the CPU)")
    base = plain(images, targets)
    _row("plain PyTorch, fp32, glibc's default malloc", base, base)
    kept = keep_freed_memory()
    print("freed memory kept for reuse (dartil.freed_memory):", "yes" if kept else "no (not glibc)")
    bf16 = args.bf16 or has_bf16()
    if not bf16:
        print("bf16 rows skipped: this CPU has no bf16 instructions (--bf16 runs them, slowly)")
    rows = (
        ("plain PyTorch, fp32", False, lambda: plain(images, targets)),
        ("plain PyTorch, channels-last", False, lambda: plain(images, targets, True)),
        ("plain PyTorch, bf16 autocast", True, lambda: plain(images, targets, bf16=True)),
        ("dartil CNNClassifier, fp32", False, lambda: dartil_cnn(frames, labels, "fp32")),
        (
            'dartil CNNClassifier, precision="bf16"',
            True,
            lambda: dartil_cnn(frames, labels, "bf16"),
        ),
        (
            'dartil, convolution="space-to-depth", fp32',
            False,
            lambda: dartil_cnn(frames, labels, "fp32", "space-to-depth"),
        ),
        (
            'dartil, convolution="space-to-depth", bf16',
            True,
            lambda: dartil_cnn(frames, labels, "bf16", "space-to-depth"),
        ),
    )
    for name, is_bf16, measure in rows:
        if bf16 or not is_bf16:
            _row(name, measure(), base)
    print("where a step's time goes (frames/s of each part alone):")
    for name, rate in breakdown(bf16):
        print(f"  {name:52s} {rate:7.0f} frames/s", flush=True)


if __name__ == "__main__":
    main()
