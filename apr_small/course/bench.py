"""Benchmark of every registered model: parameters, training speed and inference latency.

``python -m apr_small.course.bench [--image-size 64] [--models posenet ...] [--batch-size 32]``

For each model of :func:`apr_small.models.list_models`: parameter counts of the tiny
and the paper size, training throughput of the tiny model (images/s, forward +
backward + Adam step with the default loss), and inference latency (ms per image at
batch 1 and at the training batch size). Results go to ``save_result("bench", ...)``.

A model that needs another input than ``(B, C, H, W)`` images (e.g. frame sequences)
can provide ``model.example_input(batch_size, image_size) -> tensor``; a sequence or
multi-view model with an int attribute ``frames_per_sample`` (N) is fed ``(B, N, C, H, W)``,
and its speeds count all ``B * N`` images (one pose per image). A model that
fails to build or run is reported with its error instead of stopping the benchmark.
Timings are the median of a few repetitions after a warm-up, on however many CPU
threads torch uses (``--threads``); they are only comparable on the same machine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from ..losses import HomoscedasticLoss
from ..models import build_model, count_parameters, list_models
from .results import save_result

__all__ = ["bench_model", "run_bench", "main"]


def _example(model, batch: int, size: int, in_channels: int = 3) -> torch.Tensor:
    if hasattr(model, "example_input"):
        return model.example_input(batch, size)
    frames = getattr(model, "frames_per_sample", None)
    shape = (batch, in_channels, size, size) if frames is None else (batch, int(frames), in_channels, size, size)
    return torch.rand(*shape, generator=torch.Generator().manual_seed(0))


def _timeit(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_model(name: str, image_size: int = 64, batch_size: int = 32, repeats: int = 5,
                paper: bool = True) -> dict:
    """One row of the benchmark for model ``name`` (see the module docstring)."""
    row: dict = {"model": name}
    try:
        torch.manual_seed(0)
        model = build_model(name, "tiny")
        row["params_tiny"] = count_parameters(model)
        x = _example(model, batch_size, image_size)
        loss_fn = HomoscedasticLoss()
        opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=1e-4)
        out = model(x)
        target = {"t": torch.zeros_like(out["t"]), "q": torch.zeros_like(out["q"])}
        target["q"][..., 0] = 1.0

        def train_step():
            model.train()
            opt.zero_grad(set_to_none=True)
            loss_fn(model(x), target).backward()
            opt.step()

        row["train_img_per_s"] = out["t"].reshape(-1, 3).shape[0] / _timeit(train_step, repeats)
        model.eval()
        x1 = _example(model, 1, image_size)
        with torch.no_grad():
            n1 = model(x1)["t"].reshape(-1, 3).shape[0]
            row["latency_ms_b1"] = 1000 * _timeit(lambda: model(x1), repeats) / n1
            row[f"latency_ms_b{batch_size}"] = 1000 * _timeit(lambda: model(x), repeats) / out["t"].reshape(-1, 3).shape[0]
    except Exception as e:  # report, do not stop the benchmark
        row["error"] = f"{type(e).__name__}: {e}"
    if paper:
        try:
            row["params_paper"] = count_parameters(build_model(name, "paper"))
        except Exception as e:
            row["error_paper"] = f"{type(e).__name__}: {e}"
    return row


def run_bench(models: list[str] | None = None, image_size: int = 64, batch_size: int = 32, repeats: int = 5,
              paper: bool = True, save: bool = True) -> list[dict]:
    """Benchmark ``models`` (default: all registered); save as the ``bench`` result; return the rows."""
    names = models or list_models()
    known = list_models()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown model(s) {unknown}; known: {known}")
    rows = [bench_model(n, image_size, batch_size, repeats, paper) for n in names]
    if save:
        save_result("bench", {"rows": rows}, {"image_size": image_size, "batch_size": batch_size,
                                              "repeats": repeats, "threads": torch.get_num_threads(),
                                              "torch": torch.__version__})
    return rows


def format_table(rows: list[dict], batch_size: int = 32) -> str:
    """A plain-text table of the benchmark rows."""
    head = f"{'model':<12}{'params tiny':>13}{'params paper':>15}{'train img/s':>13}{'ms/img b1':>11}{f'ms/img b{batch_size}':>12}"
    lines = [head, "-" * len(head)]
    fmt = lambda v, f: format(v, f) if isinstance(v, (int, float)) else "-"  # noqa: E731
    for r in rows:
        lines.append(f"{r['model']:<12}{fmt(r.get('params_tiny'), ','):>13}{fmt(r.get('params_paper'), ','):>15}"
                     f"{fmt(r.get('train_img_per_s'), '.0f'):>13}{fmt(r.get('latency_ms_b1'), '.2f'):>11}"
                     f"{fmt(r.get(f'latency_ms_b{batch_size}'), '.3f'):>12}")
        for key in ("error", "error_paper"):
            if key in r:
                lines.append(f"    {key}: {r[key]}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(prog="python -m apr_small.course.bench", description=__doc__.splitlines()[0])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--models", nargs="*", default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-paper", action="store_true", help="skip building the paper-size models")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    rows = run_bench(a.models, a.image_size, a.batch_size, a.repeats, not a.no_paper)
    print(format_table(rows, a.batch_size))
    print(f"({time.perf_counter() - t0:.1f} s, {torch.get_num_threads()} threads, torch {torch.__version__})")
    return rows


if __name__ == "__main__":
    main()
