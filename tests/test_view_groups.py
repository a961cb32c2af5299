"""Multi-view sampling of chapter 12: view_groups and ViewGroupDataset (apr_small.data.samplers)."""

import pytest
import torch

from apr_small.data.samplers import ViewGroupDataset, view_groups


class _Frames(torch.utils.data.Dataset):
    """Two sequences, frames stored out of order, each item's image holding its own index."""

    def __init__(self, lengths=(24, 16)):
        seq, frame = [], []
        for s, n in enumerate(lengths):
            seq += [s] * n
            frame += list(range(n))
        order = torch.randperm(len(seq), generator=torch.Generator().manual_seed(3))
        self.seq = torch.tensor(seq)[order]
        self.frame = torch.tensor(frame)[order]

    def __len__(self):
        return len(self.seq)

    def __getitem__(self, i):
        return {"image": torch.full((3, 2, 2), float(i)), "t": torch.zeros(3) + i, "q": torch.tensor([1.0, 0, 0, 0])}


@pytest.mark.parametrize("mode", ["random", "sequential"])
@pytest.mark.parametrize("n", [1, 2, 4, 8])
def test_every_frame_exactly_once_within_one_sequence(mode, n):
    base = _Frames()
    g = view_groups(base.seq, base.frame, n, mode, window=8, generator=torch.Generator().manual_seed(0))
    assert g.shape == (40 // n, n)
    assert sorted(g.flatten().tolist()) == list(range(40))
    for row in g:
        assert len(set(base.seq[row].tolist())) == 1
        assert base.frame[row].tolist() == sorted(base.frame[row].tolist())


def test_sequential_groups_are_consecutive_and_random_ones_stay_in_their_block():
    base = _Frames()
    seq = view_groups(base.seq, base.frame, 4, "sequential")
    for row in seq:
        f = base.frame[row]
        assert f.tolist() == list(range(int(f[0]), int(f[0]) + 4)) and int(f[0]) % 4 == 0
    rnd = view_groups(base.seq, base.frame, 4, "random", window=10, generator=torch.Generator().manual_seed(1))
    block = 12  # 4 * ceil(10 / 4)
    assert all(len(set((base.frame[row] // block).tolist())) == 1 for row in rnd)
    assert not torch.equal(rnd.sort(0).values, seq.sort(0).values)  # shuffled within blocks


def test_remainder_and_short_sequence():
    base = _Frames(lengths=(10, 3))
    g = view_groups(base.seq, base.frame, 4, "sequential")
    assert g.shape == (4, 4)  # 10 frames: 4 + 4 + (2 + 2 repeated); 3 frames: one group with a repeat
    frames_seq0 = [base.frame[row].tolist() for row in g if int(base.seq[row[0]]) == 0]
    assert frames_seq0 == [[0, 1, 2, 3], [4, 5, 6, 7], [6, 7, 8, 9]]
    short = [base.frame[row].tolist() for row in g if int(base.seq[row[0]]) == 1]
    assert short == [[0, 0, 1, 2]]


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_views"):
        view_groups(torch.zeros(4), torch.arange(4), 0)
    with pytest.raises(ValueError, match="mode"):
        view_groups(torch.zeros(4), torch.arange(4), 2, mode="shuffled")
    with pytest.raises(ValueError, match="seq and frame"):
        view_groups(torch.zeros(4), torch.arange(5), 2)


def test_dataset_redraws_random_groups_per_epoch_and_is_seeded():
    base = _Frames()
    a, b = ViewGroupDataset(base, 4, "random", seed=0), ViewGroupDataset(base, 4, "random", seed=0)
    assert torch.equal(a.groups(), b.groups())
    first = a.groups()
    a.set_epoch(1)
    assert not torch.equal(first, a.groups()) and len(a) == 10
    a.set_epoch(0)
    assert torch.equal(first, a.groups())
    assert not torch.equal(first, ViewGroupDataset(base, 4, "random", seed=1).groups())
    s = ViewGroupDataset(base, 4, "sequential")
    before = s.groups()
    s.set_epoch(5)
    assert torch.equal(before, s.groups())
    item = a[3]
    assert item["image"].shape == (4, 3, 2, 2) and item["t"].shape == (4, 3)
    assert item["image"][:, 0, 0, 0].long().tolist() == a.groups()[3].tolist()


def test_dataset_feeds_fit_with_a_new_graph_each_epoch():
    from apr_small.train.engine import _set_epoch

    ds = ViewGroupDataset(_Frames(), 2, "random", seed=4)
    seen = set()
    for e in range(3):
        _set_epoch(ds, e)  # what fit does at the start of every epoch
        seen.add(tuple(map(tuple, ds.groups().tolist())))
    assert len(seen) == 3
