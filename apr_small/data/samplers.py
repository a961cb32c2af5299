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



# ----------------------------------------------------------------------------- Centred windows (chapter 11)
# MapNet / TransAPR test protocol: every frame is the centre of its own window, and only the
# centre's prediction is scored, so each test frame counts exactly once.

CENTRED_ENDS = ("clamp", "reflect")


def centred_windows(seq, frame, T: int, skip: int = 1, ends: str = "clamp") -> torch.Tensor:
    """Indices (N, T) of the window centred on every dataset index: row ``i`` has ``i`` in slot ``T // 2``.

    ``seq`` (N,), ``frame`` (N,) as for :func:`sequence_windows`. Slot ``k`` of row ``i`` is the frame
    ``(k - T // 2) * skip`` positions away from frame ``i`` in its own sequence (positions in the
    sequence's frames sorted by frame number; equal to frame numbers when they are consecutive).
    A window never leaves its sequence. At a sequence end (our choice, stated by ``ends``):
    ``"clamp"`` repeats the first / last frame (MapNet clamps too, but over the whole split, so
    its windows can cross into the next sequence); ``"reflect"`` mirrors about the end frame
    (positions ``-1, -2`` become ``1, 2``), clamped when the sequence is too short to mirror.
    ``T`` must be odd (an even window has no centre frame).
    """
    seq = torch.as_tensor(seq).long()
    frame = torch.as_tensor(frame).long()
    if seq.shape != frame.shape or seq.dim() != 1:
        raise ValueError(f"seq and frame must be 1-D of the same length, got {tuple(seq.shape)}, {tuple(frame.shape)}")
    if T < 1 or T % 2 == 0 or skip < 1:
        raise ValueError(f"T must be odd and >= 1 and skip >= 1, got T={T}, skip={skip}")
    if ends not in CENTRED_ENDS:
        raise ValueError(f"ends must be one of {CENTRED_ENDS}, got {ends!r}")
    offsets = (torch.arange(T) - T // 2) * skip                         # (T,)
    out = torch.empty(len(seq), T, dtype=torch.long)
    for s in seq.unique().tolist():
        members = torch.nonzero(seq == s).flatten()
        members = members[torch.argsort(frame[members], stable=True)]   # dataset indices in frame order
        n = len(members)
        pos = torch.arange(n)[:, None] + offsets                        # (n, T) positions in the sequence
        if ends == "reflect":
            pos = torch.where(pos < 0, -pos, pos)
            pos = torch.where(pos > n - 1, 2 * (n - 1) - pos, pos)
        out[members] = members[pos.clamp(0, n - 1)]
    return out


class CentredWindows(torch.utils.data.Dataset):
    """Item ``i``: the window of ``T`` frames ``skip`` apart centred on base frame ``i`` (MapNet's ``[-k, 0, +k]``).

    ``CentredWindows(base, T=3, skip=1, ends="clamp", every=1)``, stacked like :class:`SequenceDataset`
    (``image`` (T, 3, H, W), ``t`` (T, 3), ``q`` (T, 4), ...) with the centre frame at slot
    ``centre = T // 2``. ``windows`` (N, T) holds the base indices of the window centred on every
    base frame (:func:`centred_windows`; sequence ends follow ``ends``).

    ``every=1``: one item per base frame, in base order (the test protocol). ``every=k > 1`` (for
    training on a fixed number of steps; our choice): an epoch holds the windows centred on every
    ``k``-th frame of each sequence, and :meth:`set_epoch` (called by :func:`apr_small.train.fit`)
    moves that subset by one frame per epoch, so ``k`` consecutive epochs use every frame once as
    a centre. ``len`` is the number of items of one epoch, the same in every epoch.
    """

    def __init__(self, base, T: int = 3, skip: int = 1, ends: str = "clamp", every: int = 1):
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an int >= 1, got {every!r}")
        self.base, self.T, self.skip, self.ends, self.every = base, T, skip, ends, every
        self.centre = T // 2
        self.windows = centred_windows(base.seq, base.frame, T, skip, ends)
        seq, frame = torch.as_tensor(base.seq).long(), torch.as_tensor(base.frame).long()
        self._members = []                                              # per sequence, indices in frame order
        for s in dict.fromkeys(seq.tolist()):
            m = torch.nonzero(seq == s).flatten()
            self._members.append(m[torch.argsort(frame[m], stable=True)])
        self.epoch = 0
        self._centres = self.centres_of_epoch(0)

    def centres_of_epoch(self, epoch: int) -> torch.Tensor:
        """Base indices (M,) of the window centres of ``epoch``: all frames in base order when
        ``every == 1``; else positions ``epoch % every + j * every`` of each sequence (the last
        position where a sequence is too short)."""
        if self.every == 1:
            return torch.arange(len(self.windows))
        phase = epoch % self.every
        out = [m[(torch.arange(phase, phase + len(m) + self.every - 1, self.every)[: -(-len(m) // self.every)])
                 .clamp(max=len(m) - 1)] for m in self._members]
        return torch.cat(out)

    def set_epoch(self, epoch: int) -> None:
        """Use the subsample of epoch ``epoch`` (0-based) from now on."""
        self.epoch = epoch
        self._centres = self.centres_of_epoch(epoch)

    def __len__(self) -> int:
        return len(self._centres)

    def __getitem__(self, i: int) -> dict:
        return _stack([self.base[int(j)] for j in self.windows[self._centres[i]]])


@torch.no_grad()
def predict_centres(model, base, T: int = 3, skip: int = 1, ends: str = "clamp", batch_size: int = 64,
                    input_fn=None) -> dict:
    """Predict every frame of ``base`` as the centre of its :class:`CentredWindows` window.

    Returns ``t_pred`` (N, 3), ``q_pred`` (N, 4), ``t_true``, ``q_true`` (float64, base order), like
    :func:`apr_small.evaluate.predict`, but keeping only slot ``T // 2`` of each window's output
    ``(B, T, .)``: each frame is scored exactly once, from the window centred on it (TransAPR's and
    MapNet's test protocol).
    """
    from ..evaluate import predict

    windows = CentredWindows(base, T, skip, ends)
    c = windows.centre

    def centre_only(x):
        out = model(x)
        return {"t": out["t"][:, c], "q": out["q"][:, c]}

    was_training = getattr(model, "training", False)
    if hasattr(model, "eval"):
        model.eval()
    try:
        p = predict(centre_only, windows, batch_size=batch_size, input_fn=input_fn)
    finally:
        if was_training:
            model.train()
    p["t_true"] = p["t_true"].view(-1, T, 3)[:, c]
    p["q_true"] = p["q_true"].view(-1, T, 4)[:, c]
    return p


def evaluate_centres(model, base, T: int = 3, skip: int = 1, ends: str = "clamp", batch_size: int = 64,
                     input_fn=None, thresholds=None) -> dict:
    """:func:`apr_small.evaluate.pose_metrics` of :func:`predict_centres`: one error per frame of ``base``.

    ``evaluate_centres(model, test_set, T=3, skip=2)`` is the centred protocol for a sequence model
    trained on windows; its per-frame errors line up with a single-image model's
    :func:`apr_small.evaluate.evaluate` on the same ``base``.
    """
    from ..evaluate import pose_metrics

    p = predict_centres(model, base, T, skip, ends, batch_size, input_fn)
    return pose_metrics(p["t_pred"], p["q_pred"], p["t_true"], p["q_true"], thresholds)

# ----------------------------------------------------------------------------- chapter data



# Multi-view sampling (chapter 12)
# Graphs that cover every frame exactly once: MV-GNN's training and test sets (chapter 12).

VIEW_MODES = ("random", "sequential")


def view_groups(seq, frame, n_views: int, mode: str = "random", window: int = 20,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Disjoint groups of ``n_views`` frames of one sequence each: indices (M, n_views).

    ``seq`` (F,), ``frame`` (F,) give each dataset index's sequence and frame number. Each
    sequence, in frame order, is cut into groups of ``n_views`` frames, so every frame is in
    exactly one group (our choice: at test time every frame is then predicted and scored
    once; in training an epoch sees every image once, as a single-image epoch does):

    * ``mode="sequential"``: consecutive frames, ``f, f+1, ..., f+n_views-1``;
    * ``mode="random"``: the sequence is cut into blocks of ``n_views * ceil(window /
      n_views)`` consecutive frames, each block is shuffled with ``generator`` and then cut
      into groups, so the views of a group are random frames at most a block apart.

    When ``n_views`` does not divide a sequence's length, its last group is completed with
    the frames just before it (those frames are in two groups); a sequence shorter than
    ``n_views`` repeats its frames. Within a group, indices are sorted by frame number.
    """
    if n_views < 1 or window < 1:
        raise ValueError(f"n_views and window must be >= 1, got n_views={n_views}, window={window}")
    if mode not in VIEW_MODES:
        raise ValueError(f"mode must be one of {VIEW_MODES}, got {mode!r}")
    seq = torch.as_tensor(seq).long()
    frame = torch.as_tensor(frame).long()
    if seq.shape != frame.shape or seq.dim() != 1:
        raise ValueError(f"seq and frame must be (F,) tensors of one shape, got {tuple(seq.shape)}, "
                         f"{tuple(frame.shape)}")
    block = n_views * -(-window // n_views)
    groups = []
    for s in torch.unique(seq).tolist():
        idx = torch.nonzero(seq == s).flatten()
        idx = idx[torch.argsort(frame[idx], stable=True)]
        if mode == "random":
            idx = torch.cat([b[torch.randperm(len(b), generator=generator)] for b in idx.split(block)])
        if len(idx) < n_views:
            idx = idx.repeat(-(-n_views // len(idx)))[:n_views]
        full = len(idx) // n_views * n_views
        chunks = list(idx[:full].split(n_views))
        if full < len(idx):
            chunks.append(idx[-n_views:])  # the remainder, completed with the frames before it
        groups += [c[torch.argsort(frame[c], stable=True)] for c in chunks]
    return torch.stack(groups)


class ViewGroupDataset(torch.utils.data.Dataset):
    """Multi-view samples that cover every frame of ``base`` once (:func:`view_groups`).

    ``ViewGroupDataset(base, n_views=4, mode="random", window=20, seed=0)``; items are
    stacked dicts ``(n_views, ...)`` like :class:`MultiViewDataset`'s. In ``"random"`` mode
    the groups are drawn again every epoch (``set_epoch(e)``, which :func:`apr_small.train.fit`
    calls): seeded by ``(seed, e)``, so a run is reproducible and training sees new graphs
    each epoch. ``groups()`` (M, n_views) holds the base indices of the current epoch.
    """

    def __init__(self, base, n_views: int = 4, mode: str = "random", window: int = 20, seed: int = 0):
        self.base, self.n_views, self.mode, self.window, self.seed = base, n_views, mode, window, seed
        self.epoch = 0
        self._seq = torch.as_tensor(base.seq).long()
        self._frame = torch.as_tensor(base.frame).long()
        self._groups = self._draw()

    def _draw(self) -> torch.Tensor:
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        return view_groups(self._seq, self._frame, self.n_views, self.mode, self.window, generator=g)

    def set_epoch(self, epoch: int) -> None:
        """Draw the groups of epoch ``epoch`` (0-based; sequential groups never change)."""
        self.epoch = int(epoch)
        self._groups = self._draw()

    def groups(self) -> torch.Tensor:
        """Base indices (M, n_views) of this epoch's samples."""
        return self._groups.clone()

    def __len__(self) -> int:
        return len(self._groups)

    def __getitem__(self, i: int) -> dict:
        return _stack([self.base[int(j)] for j in self._groups[i]])
