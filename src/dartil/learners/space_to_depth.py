"""The paper's CNN computed faster on a CPU: the same function, a convolution that suits it.

The paper's convolution has one input channel and five 7 x 7 kernels. oneDNN runs that
shape at a few GMAC/s: an im2col GEMM with N = 5 and K = 49 keeps the vector units
idle. Cutting each image into r x r blocks (``pixel_unshuffle``: r*r channels of
H/r x W/r) turns it into a convolution with r*r input channels, r*r*5 output channels
(one per filter and output phase) and ceil((7 + r - 1) / r)-wide kernels whose taps are
the original 49 weights, placed by a fixed index (the rest zero). Its output, read in
channels-last memory order, is the original feature map in another order; the first
fully connected layer keeps its weight columns in that order, so no activation is ever
shuffled back. The products and sums are those of the direct convolution (plus zero
taps), in another order: the logits agree to float rounding (tested), and so do the
gradients, so training follows the reference up to rounding.

The ReLU and the first fully connected layer are one autograd function
(:class:`_HiddenLayer`) whose weight is stored input-major, ``(features, units)``: the
shapes oneDNN multiplies fastest here (in fp32 the backward's two products took 31 and
32 ms a batch of 64 with the weight ``(units, features)``, 18 and 26 ms so; in bf16 the
forward product 21 ms against 6), the ReLU's backward on contiguous rows, and in bf16
one contiguous cast of the weight a step and the ReLU done on the bf16 bit patterns as
int16 (a negative bf16 is a negative int16), 9x faster than ``relu_`` on bf16 here.

:class:`SpaceToDepthCNN` is built from the reference ``nn.Sequential`` (conv, ReLU,
flatten, linear, ReLU, linear), with its weights, so a fit starts from the very network
the reference would have; :meth:`SpaceToDepthCNN.reference` gives that network back.
Measured in ``benchmarks/bench_cnn.py``.
"""

from __future__ import annotations

import copy
import itertools

from dartil.learners._torch import torch_module

__all__ = ["SpaceToDepthCNN", "space_to_depth_factor"]


def space_to_depth_factor(
    height: int, width: int, kernel_size: int, sides: tuple[int, ...] = (3, 2)
) -> int:
    """The first block side r of ``sides`` for which the reformulation is exact, or 1.

    r must divide the image's sides and ``kernel_size - 1``, so that the output's sides
    (H - k + 1, or H under "same" padding, the input padded by k - 1) are whole numbers of
    blocks too. Which side is faster depends on the CPU (:func:`dartil.machine.cnn_block_side`).
    """
    for r in sides:
        if r > 1 and height % r == 0 and width % r == 0 and (kernel_size - 1) % r == 0:
            return r
    return 1


def _taps(filters: int, channels: int, kernel_size: int, r: int):
    """``(filters*r*r, channels*r*r, m, m)`` indices into the flat kernel (plus a zero).

    Output channel (f, a, b) is filter f at output phase (a, b); input channel (c, p, q) is
    image channel c at block offset (p, q); tap (i, j) of the block kernel reads pixel
    (r*i + p - a, r*j + q - b) of the original kernel, or the zero slot outside it.
    """
    torch = torch_module()
    k, m = kernel_size, (kernel_size - 1) // r + 1
    zero = filters * channels * k * k
    taps = torch.full((filters, r, r, channels, r, r, m, m), zero, dtype=torch.long)
    for f, a, b, c, p, q, i, j in itertools.product(
        range(filters), range(r), range(r), range(channels), range(r), range(r), range(m), range(m)
    ):
        u, v = r * i + p - a, r * j + q - b
        if 0 <= u < k and 0 <= v < k:
            taps[f, a, b, c, p, q, i, j] = ((f * channels + c) * k + u) * k + v
    return taps.reshape(filters * r * r, channels * r * r, m, m)


class _HiddenLayer(torch_module().autograd.Function):
    """``relu(maps) @ weight + bias`` for ``maps`` ``(n, features)``, ``weight``
    ``(features, units)``.

    ``maps`` are overwritten by the ReLU, unknown to autograd (``mark_dirty`` would need
    them returned): only for a tensor nothing else reads, here the convolution's output,
    which its backward does not need. In bf16 the ReLU on bit patterns maps a NaN with
    the sign bit set to 0 (``relu_`` would keep it).

    In fp32 the same products as ``nn.Linear`` (in another layout); where the maps are
    bf16 (autocast), bf16 products with fp32 accumulation, the weight cast once, and the
    weight's gradient returned in fp32 for the fp32 master weights.
    """

    @staticmethod
    def forward(ctx, maps, weight, bias):
        torch = torch_module()
        if maps.dtype == torch.bfloat16:
            maps.view(torch.int16).clamp_min_(0)  # ReLU on the bit patterns
        else:
            maps.relu_()
        cast = weight.to(maps.dtype)
        ctx.save_for_backward(maps, cast)
        return torch.addmm(bias.to(maps.dtype), maps, cast)

    @staticmethod
    @torch_module().autograd.function.once_differentiable  # (its products write in place)
    def backward(ctx, grad):
        torch = torch_module()
        active, weight = ctx.saved_tensors
        grad = grad.to(active.dtype)
        maps_grad = grad @ weight.t()  # then the ReLU's backward, in place
        torch.ops.aten.threshold_backward.grad_input(maps_grad, active, 0, grad_input=maps_grad)
        return maps_grad, _weight_gradient(active, grad), grad.sum(0).float()


#: Features a block of the hidden layer's weight gradient (:func:`_weight_gradient`).
_GRADIENT_ROWS = 2048


def _weight_gradient(active, grad):
    """``active.t() @ grad`` in fp32, ``(features, units)``: in fp32 by blocks of
    :data:`_GRADIENT_ROWS` features, one batched product, the rest after.

    MKL runs the whole product, hundreds of thousands of rows with an inner dimension of
    only the batch, far below its rate: the paper's (432,180 x 64 by 64 x 60) in 107 ms,
    0.39 of a large matmul's rate on the AVX2 EPYC at one thread (80.5 GFLOP/s), and by
    blocks in 74 ms (0.56); the authors' (batch 200, 120 units) in 365 and 336 ms (0.74
    and 0.80; ``benchmarks/bench_cnn.py``). Each block's products are the whole
    product's, each output a sum over the same batch in the same order: bit-identical
    on MKL (tested). In bf16 the whole product, as before (not measured on a CPU with
    bf16). ``active`` is made contiguous first (the forward's already is).
    """
    torch = torch_module()
    if active.dtype != torch.float32:
        return (active.t() @ grad).float()
    active = active.contiguous()
    (n, features), units = active.shape, grad.shape[1]
    blocks, rows = features // _GRADIENT_ROWS, _GRADIENT_ROWS
    out = torch.empty(features, units, dtype=active.dtype, device=active.device)
    if blocks:  # block b is active[:, b*rows:(b+1)*rows].t(), a (rows, n) view
        blocked = active[:, : blocks * rows].unflatten(1, (blocks, rows)).permute(1, 2, 0)
        torch.bmm(
            blocked,
            grad.expand(blocks, n, units),
            out=out[: blocks * rows].view(blocks, rows, units),
        )
    if blocks * rows < features:
        torch.mm(active[:, blocks * rows :].t(), grad, out=out[blocks * rows :])
    return out


def _padding(conv) -> tuple[int, int]:
    """The zeros a convolution pads each side with, (before, after): PyTorch's "same"
    pads k - 1 in all, the odd one after; "valid" none."""
    k = conv.kernel_size[0]
    if conv.padding == "same":
        return ((k - 1) // 2, k - 1 - (k - 1) // 2)
    if conv.padding in ("valid", (0, 0)):
        return (0, 0)
    raise ValueError(f"space-to-depth computes 'valid' or 'same' padding, not {conv.padding!r}")


# This module needs PyTorch to import (torch_module says how to install it when missing);
# CNNClassifier imports it only for convolution="space-to-depth".
_Module = torch_module().nn.Module


class SpaceToDepthCNN(_Module):
    """The reference CNN ``reference`` (see the module docs), computed on r x r blocks.

    Args:
        reference: ``nn.Sequential(Conv2d, ReLU, Flatten, Linear, ReLU, Linear)``.
        height, width: the images' size.
        factor: the block side r (:func:`space_to_depth_factor`; > 1).
    """

    def __init__(self, reference, height: int, width: int, factor: int) -> None:
        torch = torch_module()
        super().__init__()
        conv, hidden, out = reference[0], reference[3], reference[5]
        filters, channels, k, _ = conv.weight.shape
        r = factor
        if factor < 2 or height % r or width % r or (k - 1) % r:
            raise ValueError(
                f"factor {factor} does not fit {height} x {width} images and {k} x {k} kernels"
            )
        self.factor, self.filters, self.channels, self.kernel_size = r, filters, channels, k
        self.padding = _padding(conv)
        before, after = self.padding
        self.out_size = (height + before + after - k + 1, width + before + after - k + 1)
        self.weight = torch.nn.Parameter(conv.weight.detach().clone())
        self.bias = torch.nn.Parameter(conv.bias.detach().clone())
        self.register_buffer("taps", _taps(filters, channels, k, r), persistent=False)
        with torch.no_grad():  # the reference's weights; the hidden layer's, input-major,
            # in block order
            self.hidden_weight = torch.nn.Parameter(
                self._to_block_order(hidden.weight).t().contiguous()
            )
            self.hidden_bias = torch.nn.Parameter(hidden.bias.detach().clone())
        self.out = copy.deepcopy(out)

    #: For networks pickled before "same" padding was computed on blocks: none.
    padding = (0, 0)

    def __setstate__(self, state) -> None:
        # Networks pickled before the hidden weight was stored input-major (dartil 0.1
        # before 2026-12-15) held it (units, features): turn it.
        super().__setstate__(state)
        weight = self._parameters.get("hidden_weight")
        if weight is not None and weight.shape[0] == self.out.in_features != weight.shape[1]:
            self._parameters["hidden_weight"] = torch_module().nn.Parameter(
                weight.detach().t().contiguous()
            )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        weight = state_dict.get(prefix + "hidden_weight")
        if weight is not None and weight.shape[0] == self.out.in_features != weight.shape[1]:
            state_dict[prefix + "hidden_weight"] = weight.t().contiguous()  # the old layout
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _to_block_order(self, weight):
        """A (units, filter * y * x) weight's columns in block order: block row, block
        column, filter, phase row, phase column (how the block convolution's channels-last
        output lies in memory)."""
        r, (height, width) = self.factor, self.out_size
        blocks = weight.reshape(len(weight), self.filters, height // r, r, width // r, r)
        return blocks.permute(0, 2, 4, 1, 3, 5).reshape(len(weight), -1)

    def _to_reference_order(self, weight):
        r, (height, width) = self.factor, self.out_size
        blocks = weight.reshape(len(weight), height // r, width // r, self.filters, r, r)
        return blocks.permute(0, 3, 1, 4, 2, 5).reshape(len(weight), -1)

    def block_kernel(self):
        """The block convolution's kernel, from the 7 x 7 weights (differentiably)."""
        torch = torch_module()
        flat = torch.cat([self.weight.reshape(-1), self.weight.new_zeros(1)])
        return flat[self.taps].contiguous(memory_format=torch.channels_last)

    def features(self, x):
        """The convolution's output for images ``x``, flattened in block order: a
        ``(n, features)`` view of its channels-last maps."""
        torch, r = torch_module(), self.factor
        functional = torch.nn.functional
        if any(self.padding):  # "same": the zeros the reference pads with, then blocks
            before, after = self.padding
            x = functional.pad(x, (before, after, before, after))
        blocks = functional.pixel_unshuffle(x, r).contiguous(memory_format=torch.channels_last)
        maps = functional.conv2d(blocks, self.block_kernel(), self.bias.repeat_interleave(r * r))
        return maps.permute(0, 2, 3, 1).reshape(len(x), -1)

    def forward(self, x):
        # The ReLU in place: the convolution's backward needs its input, not its output.
        hidden = _HiddenLayer.apply(self.features(x), self.hidden_weight, self.hidden_bias)
        return self.out(torch_module().nn.functional.relu(hidden))

    def reference(self):
        """The reference ``nn.Sequential`` computing this network's function."""
        from dartil.learners.network import paper_network

        torch = torch_module()
        features = self.filters * self.out_size[0] * self.out_size[1]
        network = paper_network(
            self.channels,
            self.filters,
            self.kernel_size,
            features,
            self.out.in_features,
            self.out.out_features,
            "same" if any(self.padding) else "valid",
        ).to(self.weight.device)
        with torch.no_grad():
            network[0].weight.copy_(self.weight)
            network[0].bias.copy_(self.bias)
            network[3].weight.copy_(self._to_reference_order(self.hidden_weight.t()))
            network[3].bias.copy_(self.hidden_bias)
            network[5].weight.copy_(self.out.weight)
            network[5].bias.copy_(self.out.bias)
        return network
