"""Renderer benchmark: frames per second at 64x64 and seconds to render a default dataset.

    python -m apr_small.course.bench_render [--scene office] [--frames 512] [--repeats 3]

Prints the numbers and saves them with ``save_result("render_benchmark", ...)``. The
targets are 300 frames/s at 64x64 and a default one-scene dataset (train + test) in
under 20 s on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

TARGET_FPS = 300.0
TARGET_DATASET_S = 20.0


def benchmark(scene: str = "office", frames: int = 512, repeats: int = 3, size: int = 64,
              dataset: bool = True, save: bool = True) -> dict:
    """Measure the renderer; return ``{"fps_64", "dataset_s", ...}`` (best of ``repeats``)."""
    from ..config import home_dir
    from ..data import SyntheticScene
    from .results import save_result
    from ..scenes import get_scene

    sc = get_scene(scene)
    K = torch.tensor([[585 / 640 * size, 0, size / 2], [0, 585 / 640 * size, size / 2], [0, 0, 1.0]])
    T = sc.trajectory(1, frames)
    sc.render(T[:8], K, size, size)  # warm up (textures, allocator)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        sc.render(T, K, size, size)
        best = min(best, time.perf_counter() - t0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: less sensitive to other work sharing the CPU
    try:
        t0 = time.perf_counter()
        sc.render(T, K, size, size)
        fps_1 = frames / (time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    metrics = {"fps_64": frames / best, "fps_64_1thread": fps_1, "frames": frames, "size": size, "scene": scene,
               "quads": len(sc.quads), "threads": torch.get_num_threads(),
               "target_fps": TARGET_FPS, "target_dataset_s": TARGET_DATASET_S}
    if dataset:
        # Always a real render. Where no cached copy of the split exists yet (a cold build), the
        # render is also written to the scene cache, so the next chapter does not render it again.
        folder = home_dir() / "scenes"
        t0 = time.perf_counter()
        tr, te = (SyntheticScene(scene, split, image_size=size,
                                 cache=not any(folder.glob(f"{scene}_{split}_{size}x{size}_*")))
                  for split in ("train", "test"))
        metrics["dataset_s"] = time.perf_counter() - t0
        metrics["dataset_frames"] = len(tr) + len(te)
    metrics["fps_met"] = metrics["fps_64"] >= TARGET_FPS
    metrics["dataset_met"] = metrics.get("dataset_s", 0.0) <= TARGET_DATASET_S
    if save:
        save_result("render_benchmark", metrics, {"scene": scene, "frames": frames, "repeats": repeats})
    return metrics


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="office")
    p.add_argument("--frames", type=int, default=512)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    m = benchmark(args.scene, args.frames, args.repeats)
    print(f"render {args.scene} at 64x64: {m['fps_64']:.0f} frames/s (target {TARGET_FPS:.0f}, "
          f"{'met' if m['fps_met'] else 'NOT met'}; {m['threads']} torch threads, {m['quads']} quads; "
          f"{m['fps_64_1thread']:.0f} frames/s with 1 thread)")
    print(f"default dataset (train + test, {m['dataset_frames']} frames): {m['dataset_s']:.1f} s "
          f"(target {TARGET_DATASET_S:.0f} s, {'met' if m['dataset_met'] else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
