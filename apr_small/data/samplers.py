"""Samplers for sequence and multi-view models: windows of frames and graphs of views."""

from __future__ import annotations

import torch


def sequence_windows(seq, frame, T: int, skip: int = 1) -> torch.Tensor:
    """Indices (M, T) of every window ``i, i+skip, ..., i+(T-1)*skip`` of frames of one sequence.

    ``seq`` (N,), ``frame`` (N,) give each dataset index's sequence and frame number; a window
    holds frames ``f, f+skip, ...`` that all exist in the same sequence. Windows are listed
    by dataset order of their first frame (MapNet / TransAPR sampling).
    """
    seq = torch.as_tensor(seq).long()
    frame = torch.as_tensor(frame).long()
    if T < 1 or skip < 1:
        raise ValueError(f"T and skip must be >= 1, got T={T}, skip={skip}")
    lookup = {(int(s), int(f)): i for i, (s, f) in enumerate(zip(seq.tolist(), frame.tolist()))}
    out = []
    for i, (s, f) in enumerate(zip(seq.tolist(), frame.tolist())):
        idx = [lookup.get((s, f + k * skip)) for k in range(T)]
        if all(j is not None for j in idx):
            out.append(idx)
    return torch.tensor(out, dtype=torch.long).reshape(-1, T)


def _stack(items: list[dict]) -> dict:
    out = {}
    for k in items[0]:
        v = [it[k] for it in items]
        out[k] = torch.stack(v) if torch.is_tensor(v[0]) else torch.tensor(v)
    return out


class SequenceDataset(torch.utils.data.Dataset):
    """Windows of ``T`` frames ``skip`` apart from one sequence: items are stacked dicts (T, ...).

    ``SequenceDataset(base, T=3, skip=2)``; ``image`` (T, 3, H, W), ``t`` (T, 3), ``q`` (T, 4),
    ``T_wc`` (T, 4, 4), ``seq`` (T,), ``frame`` (T,); ``windows`` (M, T) holds the base indices.
    """

    def __init__(self, base, T: int = 3, skip: int = 1):
        self.base, self.T, self.skip = base, T, skip
        self.windows = sequence_windows(base.seq, base.frame, T, skip)
        if len(self.windows) == 0:
            raise ValueError(f"no window of T={T} frames with skip={skip} fits in any sequence")

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict:
        return _stack([self.base[int(j)] for j in self.windows[i]])


class MultiViewDataset(torch.utils.data.Dataset):
    """Graph / multi-view samples: ``n_views`` frames of one sequence within ``max_gap`` frames of an anchor.

    Item ``i`` takes base frame ``i`` as anchor and ``n_views - 1`` other frames of its
    sequence drawn (seeded by ``seed`` and ``i``) within ``max_gap`` frames; stacked (n_views, ...).
    """

    def __init__(self, base, n_views: int = 4, max_gap: int = 10, seed: int = 0):
        if n_views < 2:
            raise ValueError(f"n_views must be >= 2, got {n_views}")
        self.base, self.n_views, self.max_gap, self.seed = base, n_views, max_gap, seed
        self.seq = torch.as_tensor(base.seq).long()
        self.frame = torch.as_tensor(base.frame).long()

    def __len__(self) -> int:
        return len(self.seq)

    def indices(self, i: int) -> torch.Tensor:
        same = (self.seq == self.seq[i]) & ((self.frame - self.frame[i]).abs() <= self.max_gap)
        same[i] = False
        cand = torch.nonzero(same).flatten()
        g = torch.Generator().manual_seed(self.seed * 100003 + i)
        if len(cand) >= self.n_views - 1:
            pick = cand[torch.randperm(len(cand), generator=g)[: self.n_views - 1]]
        else:
            pick = cand[torch.randint(len(cand), (self.n_views - 1,), generator=g)] if len(cand) else \
                torch.full((self.n_views - 1,), i)
        pick = pick[torch.argsort(self.frame[pick])]
        return torch.cat([torch.tensor([i]), pick])

    def __getitem__(self, i: int) -> dict:
        return _stack([self.base[int(j)] for j in self.indices(i)])


# ----------------------------------------------------------------------------- chapter data

