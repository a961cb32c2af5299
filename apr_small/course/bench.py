"""Benchmark of every registered model: parameters, training speed and inference latency.

``python -m apr_small.course.bench [--image-size 64] [--models posenet ...] [--batch-size 32]``
``python -m apr_small.course.bench --steps [--families posenet ...]``   the training-step table

The **training-step table** (:func:`step_table`, ``--steps``; what ``make bench`` prints) times
each model family's real training step at its book configuration: the headline run of
:data:`~apr_small.course.protocols.PROTOCOLS` on office (its sampler, batch, loss, input,
augmentation and optimiser, through :func:`apr_small.train.engine.train_epoch` itself), at one
and at two threads, with the forward + backward FLOPs of a step
(``torch.utils.flop_counter``) and the achieved GFLOP/s against the machine's measured
3x3-convolution peak (:func:`apr_small.course.speed.conv_peak_gflops`). It is saved as the
``bench_steps`` result.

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
import time

import torch

from ..losses import HomoscedasticLoss
from ..models import build_model, count_parameters, list_models
from .results import save_result
from .speed import median_seconds

__all__ = ["bench_model", "run_bench", "step_row", "step_table", "format_step_table", "main"]


def _example(model, batch: int, size: int, in_channels: int = 3) -> torch.Tensor:
    if hasattr(model, "example_input"):
        return model.example_input(batch, size)
    frames = getattr(model, "frames_per_sample", None)
    shape = (batch, in_channels, size, size) if frames is None else (batch, int(frames), in_channels, size, size)
    return torch.rand(*shape, generator=torch.Generator().manual_seed(0))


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

        row["train_img_per_s"] = out["t"].reshape(-1, 3).shape[0] / median_seconds(train_step, 1, repeats)
        model.eval()
        x1 = _example(model, 1, image_size)
        with torch.no_grad():
            n1 = model(x1)["t"].reshape(-1, 3).shape[0]
            row["latency_ms_b1"] = 1000 * median_seconds(lambda: model(x1), 1, repeats) / n1
            row[f"latency_ms_b{batch_size}"] = 1000 * median_seconds(lambda: model(x), 1, repeats) / out["t"].reshape(-1, 3).shape[0]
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


def _setup_plan(plan):
    """The :class:`~apr_small.train.engine.Run` of ``plan`` as :func:`~apr_small.train.fit` would set it up,
    without a checkpoint (fit's defaults, then the plan's own arguments)."""
    import inspect

    from ..train.engine import fit, setup

    defaults = {k: v.default for k, v in inspect.signature(fit).parameters.items()
                if v.default is not inspect.Parameter.empty}
    kw = {k: defaults[k] for k in inspect.signature(setup).parameters if k in defaults}
    kw.update({k: v for k, v in plan.fit_kwargs.items() if k in kw})
    kw.update(loss=plan.loss, seed=plan.seed, epochs=None, max_steps=1, checkpoint_dir=None, resume=False)
    return setup(plan.model, plan.train_set, **kw)


def _train_steps(run, n: int) -> tuple[float, int]:
    """Seconds of exactly ``n`` steps of :func:`~apr_small.train.engine.train_epoch` (over as many epochs
    as they need: a small training set holds few batches), and the steps taken."""
    from ..train.engine import _epoch_batches, train_epoch

    seconds, done, epoch = 0.0, 0, 0
    while done < n:
        per_epoch = len(_epoch_batches(run, epoch)[0])
        run.max_steps = epoch * per_epoch + (n - done)  # train_epoch cuts the epoch there
        t0 = time.perf_counter()
        _, steps = train_epoch(run, epoch)
        seconds += time.perf_counter() - t0
        if steps == 0:
            raise RuntimeError("the training set holds no batch")
        done, epoch = done + steps, epoch + 1
    return seconds, done


def step_row(family: str, scene: str = "office", thread_counts=(1, 2), steps: int = 20, warmup: int = 3,
             peak: dict | None = None) -> dict:
    """One row of the training-step table: ``family``'s headline step on ``scene`` (module docstring).

    ``ms_per_step_<n>t``: the mean of ``steps`` steps after ``warmup`` (the difference of two
    timed runs of :func:`~apr_small.train.engine.train_epoch`, so the loader's start cancels);
    ``images_per_step``; ``gflop_per_step`` (forward + backward); ``gflops_<n>t`` achieved and
    ``peak_fraction_<n>t`` against ``peak[n]`` (GFLOP/s of the 3x3 conv at ``n`` threads).
    """
    from torch.utils.flop_counter import FlopCounterMode

    from .experiments import protocol_plan
    from .speed import threads

    row: dict = {"family": family}
    try:
        plan = protocol_plan(family, scene)
        run = _setup_plan(plan)
        batch = next(iter(torch.utils.data.DataLoader(plan.train_set, batch_size=run.batch_size)))
        row["images_per_step"] = int(batch["image"].shape[:-3].numel())
        row["params"] = sum(p.numel() for p in plan.model.parameters())
        with threads(1):
            with FlopCounterMode(display=False) as counter:
                _train_steps(run, 1)
        row["gflop_per_step"] = counter.get_total_flops() / 1e9
        for n in thread_counts:
            with threads(n):
                _train_steps(run, warmup)
                t_short, s_short = _train_steps(run, warmup)
                t_long, s_long = _train_steps(run, warmup + steps)
            ms = 1000.0 * (t_long - t_short) / (s_long - s_short)
            row[f"ms_per_step_{n}t"] = ms
            row[f"gflops_{n}t"] = row["gflop_per_step"] / (ms / 1000.0)
            if peak and n in peak:
                row[f"peak_fraction_{n}t"] = row[f"gflops_{n}t"] / peak[n]
    except Exception as e:  # report, do not stop the table
        row["error"] = f"{type(e).__name__}: {e}"
    return row


def step_table(families: list[str] | None = None, scene: str = "office", steps: int = 20,
               save: bool = True) -> dict:
    """:func:`step_row` for ``families`` (default: every protocol row), with the speed index and the
    conv peak measured first (kept in this table only: the ``speed_index`` result stays the one
    ``make book`` measured before the chapters ran); saved as the ``bench_steps`` result.
    Returns ``{"rows", "speed"}``."""
    from .protocols import PROTOCOLS
    from .speed import measure

    names = families or list(PROTOCOLS)
    unknown = [n for n in names if n not in PROTOCOLS]
    if unknown:
        raise ValueError(f"unknown famil{'y' if len(unknown) == 1 else 'ies'} {unknown}; known: {list(PROTOCOLS)}")
    speed = measure(save=False)  # the build's speed index is the one measured before the chapters ran
    peak = {1: speed["conv_peak_gflops_1t"], 2: speed["conv_peak_gflops_2t"]}
    rows = [step_row(n, scene, steps=steps, peak=peak) for n in names]
    out = {"rows": rows, "speed": speed}
    if save:
        save_result("bench_steps", out, {"scene": scene, "timed_steps": steps, "torch": torch.__version__})
    return out


def format_step_table(table: dict) -> str:
    """The training-step table as markdown (one row per family), under a line with the speed index."""
    sp = table["speed"]
    fmt = lambda v, f: format(v, f) if isinstance(v, (int, float)) else "–"  # noqa: E731
    lines = [f"speed index {sp['reference_step_ms']:.1f} ms per reference step; 3x3-conv peak "
             f"{sp['conv_peak_gflops_1t']:.1f} GFLOP/s at 1 thread, {sp['conv_peak_gflops_2t']:.1f} at 2 "
             f"({sp['measured_at']})", "",
             "| family | images/step | GFLOP/step | ms/step 1 thread | ms/step 2 threads | GFLOP/s 1 t | "
             "of peak 1 t | GFLOP/s 2 t | of peak 2 t | 2 jobs x 1 t against 1 job x 2 t |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in table["rows"]:
        if "error" in r:
            lines.append(f"| {r['family']} | {r['error']} |")
            continue
        pct = lambda v: f"{100 * v:.0f} %" if isinstance(v, float) else "–"  # noqa: E731
        gain_text = lambda g: "–" if g is None else f"{g:.2f}x"  # noqa: E731
        lines.append(f"| {r['family']} | {r['images_per_step']} | {fmt(r['gflop_per_step'], '.2f')} | "
                     f"{fmt(r.get('ms_per_step_1t'), '.1f')} | {fmt(r.get('ms_per_step_2t'), '.1f')} | "
                     f"{fmt(r.get('gflops_1t'), '.1f')} | {pct(r.get('peak_fraction_1t'))} | "
                     f"{fmt(r.get('gflops_2t'), '.1f')} | {pct(r.get('peak_fraction_2t'))} | "
                     f"{gain_text(two_jobs_gain(r))} |")
    lines += ["", "Last column: 2 x (ms at 2 threads) / (ms at 1 thread), the thread layout (see the build report)."]
    return "\n".join(lines)


def two_jobs_gain(row: dict) -> float | None:
    """Throughput of two one-thread jobs against one two-thread job: ``2 ms_2t / ms_1t`` (None when unmeasured)."""
    one, two = row.get("ms_per_step_1t"), row.get("ms_per_step_2t")
    if not isinstance(one, (int, float)) or not isinstance(two, (int, float)) or one <= 0:
        return None
    return 2.0 * two / one


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(prog="python -m apr_small.course.bench", description=__doc__.splitlines()[0])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--models", nargs="*", default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-paper", action="store_true", help="skip building the paper-size models")
    p.add_argument("--steps", action="store_true",
                   help="the training-step table of every family at its book configuration instead")
    p.add_argument("--families", nargs="*", default=None, help="with --steps: these protocol families only")
    p.add_argument("--timed-steps", type=int, default=20, help="with --steps: steps timed per family and thread count")
    a = p.parse_args(argv)
    if a.steps:
        t0 = time.perf_counter()
        table = step_table(a.families, steps=a.timed_steps)
        print(format_step_table(table))
        print(f"({time.perf_counter() - t0:.1f} s, torch {torch.__version__})")
        return table["rows"]
    if a.threads:
        torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    rows = run_bench(a.models, a.image_size, a.batch_size, a.repeats, not a.no_paper)
    print(format_table(rows, a.batch_size))
    print(f"({time.perf_counter() - t0:.1f} s, {torch.get_num_threads()} threads, torch {torch.__version__})")
    return rows


if __name__ == "__main__":
    main()
