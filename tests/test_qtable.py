"""The exact vectorized key table of the tabular learner (model §7): ids against a
Python dict, collisions, duplicates within a batch, growth, checkpoints, digit packing."""

import io

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dbelief.rl.qtable import DigitKeyTable, KeyTable, pack_digits


def dict_ids(ref: dict, rows: list, insert: bool) -> list[int]:
    """What a Python dict gives ``rows`` (tuples), filled in their order."""
    if insert:
        for row in rows:
            ref.setdefault(row, len(ref))
    return [ref.get(row, -1) for row in rows]


def rows_of(t: torch.Tensor) -> list:
    return list(map(tuple, t.tolist()))


@pytest.fixture
def one_thread():
    """Torch on one thread, as the training loop runs it (``num_threads: 1``): these are many
    small ops, which extra threads slow down on a busy machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_million_keys_match_a_dict(one_thread):
    g = torch.Generator().manual_seed(0)
    n = 1_000_000
    keys = torch.randint(-(2**63), 2**63 - 1, (n, 2), generator=g)
    # keys that share one word with many others, and repeats across and within batches
    keys[: n // 4, 0] = torch.randint(-3, 3, (n // 4,), generator=g)
    keys[n // 4 : n // 2, 1] = 7
    keys[n // 2 :: 3] = keys[torch.randint(n // 2, (len(keys[n // 2 :: 3]),), generator=g)]
    keys = keys[torch.randperm(n, generator=g)]
    rows = rows_of(keys)
    table, ref = KeyTable(2, capacity=16), {}  # grows 17 times
    i = 0
    for size in [1, 7, 256, 4096, 4096, 4096, 30_000] * 100:  # uneven batches
        if i >= n:
            break
        got = table.insert(keys[i : i + size]).tolist()
        assert got == dict_ids(ref, rows[i : i + size], insert=True)
        i += size
    assert len(table) == len(ref) and len(table) <= table.max_load * table.capacity
    assert table.capacity & (table.capacity - 1) == 0  # doubled from 16
    assert table.find(keys).tolist() == dict_ids(ref, rows, insert=False)
    absent = torch.randint(-(2**63), 2**63 - 1, (4096, 2), generator=g)
    absent[:2048, 0] = keys[:2048, 0]  # one word in common with a stored key
    assert table.find(absent).tolist() == dict_ids(ref, rows_of(absent), insert=False)
    assert torch.equal(table.keys()[table.find(keys)], keys)


def test_new_keys_colliding_and_repeated_within_one_batch():
    # 16 slots at load 0.9: the batch's new keys crowd each other's probes
    table = KeyTable(2, capacity=16, max_load=0.9)
    batch = torch.tensor([[5, 1], [3, 2], [5, 1], [0, 0], [3, 2], [7, 7], [1, 5], [0, 0]])
    assert table.insert(batch).tolist() == [0, 1, 0, 2, 1, 3, 4, 2]  # first occurrence first
    assert table.capacity == 16
    more = torch.tensor([[0, 0], [9, 9], [5, 1], [9, 9], [-1, -1], [1, 5]])
    assert table.insert(more).tolist() == [2, 5, 0, 5, 6, 4]
    assert table.find(torch.tensor([[5, 1], [1, 1], [5, 5], [9, 9]])).tolist() == [0, -1, -1, 5]


def test_keys_sharing_one_home_slot():
    table = KeyTable(1, capacity=64, max_load=0.9)
    cand = torch.arange(200_000).unsqueeze(-1)
    home = table.home(cand)
    same = cand[home == 5][:30]  # 30 keys whose probes all start at slot 5
    assert same.shape[0] == 30
    order = torch.randperm(30, generator=torch.Generator().manual_seed(0))
    batch = torch.cat([same[order], same[order[:20]]])  # 50 rows: no growth at 0.9 · 64
    assert table.insert(batch).tolist() == list(range(30)) + list(range(20))
    assert table.capacity == 64
    assert table.find(same).tolist() == order.argsort().tolist()
    assert table.find(cand[home == 5][30:60]).tolist() == [-1] * 30


def test_zero_key_and_sign_bits():
    table = KeyTable(2)
    # empty slots hold zero words: an absent all-zero key must still be absent
    assert table.find(torch.zeros(3, 2, dtype=torch.long)).tolist() == [-1, -1, -1]
    edge = torch.tensor([[0, 0], [-1, 0], [0, -1], [-(2**63), 2**63 - 1], [2**63 - 1, -(2**63)]])
    assert table.insert(edge).tolist() == [0, 1, 2, 3, 4]
    assert table.find(edge.flip(0)).tolist() == [4, 3, 2, 1, 0]


def test_empty_batch():
    table = KeyTable(3)
    assert table.insert(torch.empty(0, 3, dtype=torch.long)).shape == (0,)
    assert table.find(torch.empty(0, 3, dtype=torch.long)).shape == (0,) and len(table) == 0


KEY = st.tuples(st.integers(-3, 3), st.integers(-3, 3))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(KEY, max_size=30), max_size=8))
def test_random_batches_match_a_dict(batches):
    table, ref = KeyTable(2, capacity=2, max_load=0.75), {}
    for rows in batches:
        batch = torch.tensor(rows, dtype=torch.long).reshape(-1, 2)
        assert table.insert(batch).tolist() == dict_ids(ref, rows_of(batch), insert=True)
        assert len(table) <= table.max_load * table.capacity
    probe = torch.tensor([(a, b) for a in range(-4, 5) for b in range(-4, 5)])
    assert table.find(probe).tolist() == dict_ids(ref, rows_of(probe), insert=False)


def test_state_dict_round_trip():
    g = torch.Generator().manual_seed(3)
    table = KeyTable(2, capacity=16)
    keys = torch.randint(-100, 100, (5000, 2), generator=g)
    ids = table.insert(keys)
    buf = io.BytesIO()
    torch.save(table.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    assert set(state) == {"keys"} and state["keys"].shape == (len(table), 2)
    other = KeyTable(2)
    other.load_state_dict(state)
    assert len(other) == len(table) and torch.equal(other.find(keys), ids)
    new = torch.tensor([[1000, 1000], [keys[0, 0].item(), keys[0, 1].item()]])
    assert other.insert(new).tolist() == [len(table), ids[0].item()]  # ids continue


@pytest.mark.parametrize("state, match", [
    ({"words": [], "folds": []}, r"got \['folds', 'words'\]"),  # the pre-hash key index
    ({"keys": torch.zeros(3, 3, dtype=torch.long)}, r"\(N, 2\).*\(3, 3\)"),
    ({"keys": torch.zeros(3, 2)}, "torch.float32"),
    ({"keys": torch.tensor([[1, 2], [3, 4], [1, 2]])}, "repeated"),
])
def test_bad_state(state, match):
    with pytest.raises(ValueError, match=match):
        KeyTable(2).load_state_dict(state)


def test_bad_arguments():
    table = KeyTable(2)
    with pytest.raises(TypeError, match="int64"):
        table.find(torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        table.insert(torch.zeros(2, 3, dtype=torch.long))
    for kw, match in [({"n_words": 0}, "n_words"), ({"n_words": 2, "capacity": 0}, "capacity"),
                      ({"n_words": 2, "max_load": 1.0}, "max_load")]:
        with pytest.raises(ValueError, match=match):
            KeyTable(**kw)
    with pytest.raises(ValueError, match="base"):
        DigitKeyTable(4, base=1)
    with pytest.raises(ValueError, match=r"\(B, 4\)"):
        DigitKeyTable(4, base=11).lookup(torch.zeros(1, 5, dtype=torch.long))


def test_pack_digits_hand_computed():
    d = torch.tensor([[1, 2, 0, 3], [15] * 4])
    # 4-bit fields, 16 per word: 1 + 2·16 + 3·16^3 = 12321
    assert pack_digits(d, bits=4, n_words=1).tolist() == [[12321], [0xFFFF]]
    # a full word of 15s is all 64 bits set: -1 as int64
    assert pack_digits(torch.full((1, 17), 15), bits=4, n_words=2).tolist() == [[-1, 15]]
    with pytest.raises(ValueError, match="do not fit"):
        pack_digits(torch.zeros(1, 17, dtype=torch.long), bits=4, n_words=1)


def test_digit_key_is_exact():
    # the learner's key: 30 belief digits + heading + holding, base 11 -> two words
    table = DigitKeyTable(32, base=11)
    assert table.n_words == 2 and DigitKeyTable(40, base=11).n_words == 3
    g = torch.Generator().manual_seed(1)
    d = torch.randint(11, (2000, 32), generator=g)
    d = torch.cat([d, d[:300]])
    rows = table.add(d)
    assert torch.equal(rows[:300], rows[2000:])
    assert len(table) == torch.unique(d, dim=0).shape[0]
    for col in (0, 15, 16, 31):  # one digit off, at each word's ends
        d2 = d.clone()
        d2[:, col] = (d2[:, col] + 1) % 11
        assert (table.lookup(d2)[:50] != rows[:50]).all()
    assert torch.equal(table.lookup(d), rows)


@pytest.mark.cuda
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(4)
    keys = torch.randint(-50, 50, (20_000, 2), generator=g)
    cpu, gpu = KeyTable(2, capacity=16), KeyTable(2, capacity=16, device="cuda")
    for batch in keys.split(3000):
        assert torch.equal(gpu.insert(batch.cuda()).cpu(), cpu.insert(batch))
    assert gpu.slot_ids.device.type == "cuda" and len(gpu) == len(cpu)
    assert torch.equal(gpu.find(keys.cuda()).cpu(), cpu.find(keys))


def test_insert_from_a_probe_is_the_plain_insert_and_a_stale_probe_is_searched_again():
    """``insert(words, probe)`` with the probe of those keys (rows picked from a larger
    probe, repeats and found keys included) gives the ids and the table of a plain insert,
    without searching; a probe from before a change of the table is not trusted."""
    g = torch.Generator().manual_seed(5)
    old = torch.randint(-2**62, 2**62, (3000, 2), generator=g)
    batch = torch.cat([old[:500], torch.randint(-2**62, 2**62, (700, 2), generator=g)])
    batch = torch.cat([batch, batch[600:650]])[torch.randperm(1250, generator=g)]
    a, b = KeyTable(2, capacity=8192), KeyTable(2, capacity=8192)
    a.insert(old), b.insert(old)
    ids, stops, version = a.probe(batch)
    assert torch.equal(ids, a.find(batch)) and version == a.version
    pick = torch.arange(100, 1250)
    searched = []
    find = a._find
    a._find = lambda w: searched.append(w.shape[0]) or find(w)
    got = a.insert(batch[pick], (ids[pick], stops[pick], version))
    assert searched == [] and a.version != version
    assert torch.equal(got, b.insert(batch[pick])) and torch.equal(a.keys(), b.keys())
    # stale: the table changed since; the keys are searched again and get their real ids
    more = torch.randint(-2**62, 2**62, (10, 2), generator=g)
    ids, stops, version = a.probe(more)
    a.insert(more[:3])
    searched.clear()
    got = a.insert(more, (ids, stops, version))
    assert searched == [10] and torch.equal(got, b.insert(more)) and torch.equal(a.keys(), b.keys())
