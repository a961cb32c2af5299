"""How fast this machine trains today: the speed index and the 3x3-convolution peak.

``python -m apr_small.course.speed``  prints both and saves them as the ``speed_index`` result.

The **speed index** is the time of one *reference step*: one optimisation step of PoseNet
tiny (batch 32, 64 x 64 px, channels-last, fused Adam, the learned-weight L1 loss) on
**one** CPU thread, the median of 30 timed steps after 5 warm-up steps. The same machine
varies by about 1.6x between days (other tenants, clocks), so a build's seconds mean little
alone; divided by the index they become *reference steps*, which are comparable across days
and are what a chapter's cost is planned in (DESIGN.md, Budgets). ``make book`` measures the
index first, and the build report prints each chapter's seconds next to it.

The **3x3-conv peak** is the arithmetic rate of a large, well-shaped convolution (64 -> 64
channels, 3 x 3, 32 x 32 px, batch 32, channels-last, forward only), the best this CPU and
PyTorch's kernels reach on the operation the models are made of; :mod:`apr_small.course.bench`
reports each model's achieved GFLOP/s against it.
"""

from __future__ import annotations

import argparse
import statistics
import time
from contextlib import contextmanager

import torch

from ..losses import HomoscedasticLoss
from ..models import build_model
from .results import save_result

__all__ = ["REFERENCE", "threads", "median_seconds", "reference_step_ms", "conv_peak_gflops", "measure", "main"]

#: the reference step (the speed index's definition)
REFERENCE = {"model": "posenet", "size": "tiny", "batch_size": 32, "image_size": 64, "threads": 1,
             "warmup": 5, "steps": 30}


@contextmanager
def threads(n: int):
    """Run the block with ``torch.set_num_threads(n)``, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def median_seconds(fn, warmup: int, repeats: int) -> float:
    """The median wall-clock seconds of ``repeats`` calls of ``fn()``, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def reference_step_ms(steps: int = REFERENCE["steps"], warmup: int = REFERENCE["warmup"]) -> float:
    """The speed index: the median ms of one reference step (see the module docstring), on one thread."""
    r = REFERENCE
    with threads(r["threads"]):
        gen = torch.Generator().manual_seed(0)
        torch.manual_seed(0)
        model = build_model(r["model"], r["size"]).to(memory_format=torch.channels_last)
        loss_fn = HomoscedasticLoss()
        opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=1e-3, fused=True)
        x = torch.rand(r["batch_size"], 3, r["image_size"], r["image_size"], generator=gen)
        x = x.contiguous(memory_format=torch.channels_last)
        q = torch.nn.functional.normalize(torch.randn(r["batch_size"], 4, generator=gen), dim=-1)
        target = {"t": torch.randn(r["batch_size"], 3, generator=gen), "q": q}
        model.train()

        def step():
            opt.zero_grad(set_to_none=True)
            loss_fn(model(x), target).backward()
            opt.step()

        return 1000.0 * median_seconds(step, warmup, steps)


def conv_peak_gflops(n_threads: int = 1, repeats: int = 10) -> float:
    """GFLOP/s of a 64->64-channel 3x3 convolution on (32, 64, 32, 32) channels-last input, forward only."""
    with threads(n_threads), torch.no_grad():
        gen = torch.Generator().manual_seed(0)
        conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).to(memory_format=torch.channels_last)
        x = torch.rand(32, 64, 32, 32, generator=gen).contiguous(memory_format=torch.channels_last)
        flops = 2 * x.shape[0] * 64 * 64 * 9 * 32 * 32  # multiply-adds x 2
        seconds = median_seconds(lambda: conv(x), 2, repeats)
    return flops / seconds / 1e9


def measure(save: bool = True) -> dict:
    """The speed index and the conv peak at 1 and 2 threads; saved as the ``speed_index`` result."""
    out = {"reference_step_ms": reference_step_ms(),
           "conv_peak_gflops_1t": conv_peak_gflops(1), "conv_peak_gflops_2t": conv_peak_gflops(2),
           "measured_at": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    if save:
        save_result("speed_index", out, {"reference": REFERENCE, "torch": torch.__version__})
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m apr_small.course.speed", description=__doc__.split("\n\n")[0])
    p.add_argument("--no-save", action="store_true", help="print only; do not write the speed_index result")
    args = p.parse_args(argv)
    out = measure(save=not args.no_save)
    print(f"speed index: {out['reference_step_ms']:.1f} ms per reference step (PoseNet tiny, batch 32, 64 px, "
          f"1 thread); 3x3-conv peak {out['conv_peak_gflops_1t']:.1f} GFLOP/s at 1 thread, "
          f"{out['conv_peak_gflops_2t']:.1f} at 2")
    return out


if __name__ == "__main__":
    main()
